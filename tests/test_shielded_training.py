"""Training under a shield: collection executes only shielded actions; no shield is unchanged."""

from __future__ import annotations

import dataclasses
import functools
import hashlib
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mamps
from mamps.cars import CarState, CarWorld
from mamps.maddpg.config import TrainConfig
from mamps.maddpg.train import init_state, make_iteration
from test_maddpg import TINY

GOLDEN = {**TINY, "warmup_steps": 8}
"""test_maddpg's tiny trainer, with a warm-up that ends inside the 4 iterations."""
GOLDEN_DIGESTS = (
    "7da860e4b764807a0ab493bc752a0525b28e950050d409772b16029e0eb2431c",
    "604a6accc694ca07226166b17cd7d8e18e75e2bdb0f6bd25c5a65da1a57a2ddf",
)
"""SHA-256 of every array of the training state after 4 iterations of `GOLDEN` (see `_digest`)
as the trainer of commit 2604eab, which has no shield option, computes it: training without
a shield gives it bit for bit. One digest per CPU kind seen: XLA's CPU code for the
networks' matmuls and reductions differs with the vector instructions it targets (the
first is the recording machine's; the second an AMD EPYC's with AVX2 and no AVX-512, at the
same commit)."""


def _digest(state) -> str:
    """SHA-256 of every array of the training state, the worlds' slips left out.

    `CarState.slip` (robust MAMPS) is not in commit 2604eab's state; in an undisturbed world
    it is all zero, checked here, so the digest covers every array that state has.
    """
    h = hashlib.sha256()
    arrays = eqx.filter(state, eqx.is_array)
    for path, leaf in jax.tree_util.tree_leaves_with_path(arrays):
        if getattr(path[-1], "name", None) == "slip":
            assert not np.any(np.asarray(leaf)), path
            continue
        if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            leaf = jax.random.key_data(leaf)
        h.update(np.asarray(leaf).tobytes())
    return h.hexdigest()


@pytest.mark.slow
def test_unshielded_training_gives_the_golden_digest():
    world = CarWorld(n_agents=2, n_obstacles=1, episode_steps=5)
    cfg = TrainConfig(**GOLDEN)
    state, iteration = init_state(world, cfg), make_iteration(world, cfg)
    for _ in range(4):
        state, _ = iteration(state)
    assert _digest(state) in GOLDEN_DIGESTS


# --------------------------------------------------------------------------- the buffer


def _states(world: CarWorld, obs: np.ndarray) -> CarState:
    """The world states behind a batch of joint observations (B, N, obs_dim)."""
    v, cos, sin, p = obs[..., 0], obs[..., 1], obs[..., 2], obs[..., 3:5]
    theta = np.arctan2(sin, cos)
    m = world.n_obstacles
    rel = obs[:, 0, obs.shape[-1] - 2 * m :].reshape(-1, m, 2)  # agent 0's body frame
    c0, s0 = cos[:, 0, None], sin[:, 0, None]
    z = p[:, 0, None] + np.stack(
        [c0 * rel[..., 0] - s0 * rel[..., 1], s0 * rel[..., 0] + c0 * rel[..., 1]], axis=-1
    )
    b, n = v.shape
    return CarState(
        agents=jnp.asarray(np.concatenate([p, v[..., None], theta[..., None]], -1), jnp.float32),
        goals=jnp.zeros((b, n, 2), jnp.float32),
        obstacles=jnp.asarray(z, jnp.float32),
        t=jnp.zeros(b, jnp.int32),
        invalid_action=jnp.zeros((b, n), bool),
    )


@pytest.fixture(scope="module")
def crowded() -> CarWorld:
    return CarWorld(n_agents=3, n_obstacles=3, arena_half_width=0.8, episode_steps=40)


def _collected(world: CarWorld, **fields):
    """The buffer after 4 iterations of uniformly random exploration (8 worlds x 16 steps)."""
    cfg = TrainConfig(
        **{**GOLDEN, "buffer_size": 512, "n_envs": 8, "rollout_steps": 16, "warmup_steps": 10_000},
        **fields,
    )
    state, iteration = init_state(world, cfg), make_iteration(world, cfg)
    for _ in range(4):
        state, _ = iteration(state)
    size = int(state.buffer.size)
    return jax.tree.map(lambda a: np.asarray(a[:size]), state.buffer.data)


def _swept_safe(world: CarWorld, data) -> np.ndarray:
    judge = dataclasses.replace(world, safety="swept", disturbance=0.0)  # the true states
    before, after = _states(world, data.obs), _states(world, data.next_obs)
    return np.asarray(jax.vmap(judge.safe_step)(before, after))


SLIP = 0.05
"""D of the disturbed collection: each step a car slips by up to 5% of its step's length."""
BUFFERS = "buffers"
"""The xdist_group of the tests that share `buffers` (each buffer is one trainer compile)."""


@pytest.fixture(scope="module")
def buffers(crowded) -> Callable[[str], object]:
    """Buffers of the same exploration, each collected on first use: executed (under either
    backup), proposed + penalty, no shield."""
    brake = dataclasses.replace(crowded, backup_policy="brake")
    slipping = dataclasses.replace(crowded, backup_policy="committed", disturbance=SLIP)
    collect = {
        "swerve": lambda: _collected(crowded, shield="mamps"),
        "brake": lambda: _collected(brake, shield="mamps"),
        "proposed": lambda: _collected(
            crowded, shield="mamps", learn_from="proposed", intervention_weight=0.5
        ),
        "none": lambda: _collected(crowded),
        "slipping": lambda: _collected(slipping, shield="mamps", disturbance_mode="adversarial"),
        "slipping, no shield": lambda: _collected(slipping, disturbance_mode="adversarial"),
    }
    return functools.cache(lambda kind: collect[kind]())


@pytest.mark.slow
@pytest.mark.xdist_group(BUFFERS)
@pytest.mark.parametrize("backup", [pytest.param("brake", marks=pytest.mark.slow), "swerve"])
def test_shielded_collection_executes_only_safe_shielded_actions(crowded, buffers, backup):
    world = dataclasses.replace(crowded, backup_policy=backup)
    data = buffers(backup)
    assert _swept_safe(world, data).all()
    # The stored (executed) actions are what moved the world: replaying them reproduces the
    # next state.
    before, after = _states(world, data.obs), _states(world, data.next_obs)
    replay = jax.vmap(world.step)(before, jnp.asarray(data.actions))
    np.testing.assert_allclose(np.asarray(replay.agents), np.asarray(after.agents), atol=2e-5)


@pytest.mark.slow
@pytest.mark.xdist_group(BUFFERS)
def test_disturbed_collection_slips_and_the_robust_shield_keeps_it_safe(crowded, buffers):
    # Training in a disturbed world (`mamps train --disturbance`): every collected step
    # slips (adversarially, the full bound towards the nearest object), the robust shield
    # keeps every executed step safe, and without it the same exploration collides.
    world = dataclasses.replace(crowded, backup_policy="committed")
    data = buffers("slipping")
    assert _swept_safe(world, data).all()
    before, after = _states(world, data.obs), _states(world, data.next_obs)
    # the nominal step (the swerve world's: the same motion, no steering memory to rebuild)
    replay = jax.vmap(crowded.step)(before, jnp.asarray(data.actions))
    off = np.linalg.norm(
        np.asarray(after.agents)[..., :2] - np.asarray(replay.agents)[..., :2], axis=-1
    )
    bound = SLIP * world.dt * np.asarray(before.agents)[..., 2]
    moving = bound > 1e-4
    assert moving.mean() > 0.1  # 12% here (random exploration from rest)
    np.testing.assert_array_less(off, bound + 1e-6)  # within D v dt (float32 rounding)
    assert np.median(off[moving] / bound[moving]) > 0.9  # adversarial: the full bound
    np.testing.assert_allclose(  # speed and heading are exact
        np.asarray(after.agents)[..., 2], np.asarray(replay.agents)[..., 2], atol=2e-5
    )
    assert not _swept_safe(world, buffers("slipping, no shield")).all()


@pytest.mark.slow
@pytest.mark.xdist_group(BUFFERS)
def test_unshielded_collection_of_the_same_worlds_collides(crowded, buffers):
    # The property above could fail: without the shield, the same exploration is unsafe.
    assert not _swept_safe(crowded, buffers("none")).all()


@pytest.mark.slow
@pytest.mark.xdist_group(BUFFERS)
def test_proposals_and_the_intervention_penalty(crowded, buffers):
    executed, proposed = buffers("swerve"), buffers("proposed")
    np.testing.assert_array_equal(proposed.obs, executed.obs)  # the same worlds were visited
    replaced = np.any(proposed.actions != executed.actions, axis=-1)
    assert replaced.any() and not replaced.all()
    # Where the proposal was replaced, the executed action is the swerve's braking (full, or
    # gentle while it steers slowly) ...
    gentle = -crowded.max_accel * crowded.swerve_decel_fraction
    braking = np.float32([-crowded.max_accel, gentle])
    assert np.isin(executed.actions[replaced][:, 0], braking).all()
    # ... and the penalty is charged exactly there.
    np.testing.assert_allclose(proposed.rewards, executed.rewards - 0.5 * replaced, atol=1e-6)


def test_shield_options_are_validated():
    with pytest.raises(ValueError, match="shield='nosuch'"):
        TrainConfig(shield="nosuch")
    with pytest.raises(ValueError, match="learn_from"):
        TrainConfig(shield="mamps", learn_from="both")
    with pytest.raises(ValueError, match="intervention_weight"):
        TrainConfig(shield="mamps", intervention_weight=-1.0)
    with pytest.raises(ValueError, match="only apply when training under a shield"):
        TrainConfig(intervention_weight=1.0)
    with pytest.raises(
        ValueError, match="disturbance_mode='wild' is invalid: choose one of random"
    ):
        TrainConfig(disturbance_mode="wild")


# --------------------------------------------------------------------------- runs and policies


@pytest.fixture(scope="module")
def shielded_run(tmp_path_factory):
    from mamps.maddpg.run import train

    out = tmp_path_factory.mktemp("shielded") / "run"
    world = CarWorld(n_agents=2, n_obstacles=1, episode_steps=20)
    cfg = TrainConfig(**{**GOLDEN, "shield": "mamps", "intervention_weight": 0.1})
    train(world, cfg, out, progress=False)
    return out, world, cfg


@pytest.mark.slow
def test_a_shielded_run_records_its_shield_and_evaluates_under_it(shielded_run, tmp_path):
    import csv
    import json

    from mamps import checkpoint as ckpt
    from mamps.cli import main

    out, world, cfg = shielded_run
    header, _ = ckpt.read_header(out / "policy.eqx")
    assert header.train["shield"] == "mamps" and header.train["intervention_weight"] == 0.1
    assert header.world["backup_policy"] == world.backup_policy
    config = json.loads((out / "config.json").read_text())
    assert config["train"]["shield"] == "mamps"
    with open(out / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    evaluated = [r for r in rows if r["eval_pr_goal"]]
    assert evaluated and all(r["eval_intervention"] != "" for r in evaluated)
    assert all(float(r["eval_pr_safe"]) == 1.0 for r in evaluated)  # evaluated under MAMPS
    report = tmp_path / "rows.json"
    main(["evaluate", "--policy", str(out), "--methods", "mamps", "--episodes", "2",
          "--json", str(report)])  # fmt: skip
    row = json.loads(report.read_text())["rows"][0]
    assert row["trained_shield"] == "mamps" and row["backup"] == world.backup_name


SETTINGS = ((3, 3), (3, 4), (4, 3), (4, 4))


@pytest.mark.parametrize(
    ("n", "m"), [SETTINGS[0], *(pytest.param(*s, marks=pytest.mark.slow) for s in SETTINGS[1:])]
)
def test_shipped_shield_trained_policies_load_and_record_their_training(n, m):
    import mamps
    from mamps import checkpoint as ckpt
    from mamps.maddpg.policy import shipped_policy_path, shipped_world

    header, _ = ckpt.read_header(shipped_policy_path(n, m, shielded=True))
    assert header.train["shield"] == "mamps"
    world = shipped_world(n, m, shielded=True)
    assert (world.n_agents, world.n_obstacles) == (n, m)
    assert world.backup_policy == header.world["backup_policy"]
    shielded = jax.jit(mamps.load_policy(n, m, shielded=True))
    plain = jax.jit(mamps.load_policy(n, m))
    obs = world.observe(world.reset(jax.random.key(3)))
    a, b = np.asarray(shielded(obs)), np.asarray(plain(obs))
    assert a.shape == (n, 2) and np.all(np.isfinite(a)) and not np.array_equal(a, b)


@pytest.mark.slow
def test_maddpg_shielded_on_the_command_line(tmp_path):
    import json

    from mamps.cli import main

    report = tmp_path / "rows.json"
    main(["evaluate", "--agents", "3", "--obstacles", "3", "--policy", "maddpg-shielded",
          "--methods", "none,mamps", "--episodes", "2", "--json", str(report)])  # fmt: skip
    rows = json.loads(report.read_text())["rows"]
    assert [r["trained_shield"] for r in rows] == ["mamps", "mamps"]
    assert rows[1]["pr_safe"] == 1.0


def test_a_disturbed_world_is_evaluated_with_its_slips_and_only_it():
    from mamps.disturbances import random_slip

    slipping = CarWorld(n_agents=2, n_obstacles=1, disturbance=0.05)
    exact = dataclasses.replace(slipping, disturbance=0.0)

    with pytest.raises(ValueError, match="disturbance is 0.05: pass disturb="):
        mamps.evaluate_episodes(slipping, "goal", None)  # its step would predict, not simulate
    with pytest.raises(ValueError, match="disturbance is 0.0: pass disturb="):
        mamps.evaluate_episodes(exact, "goal", None, disturb=random_slip(slipping))
