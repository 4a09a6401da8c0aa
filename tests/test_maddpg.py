"""MADDPG trainer: losses by hand, soft updates, replay buffer, checkpoints, CLI, learning."""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mamps
from mamps import checkpoint as ckpt
from mamps.cars import CarWorld
from mamps.cli import main
from mamps.maddpg import buffer as rb
from mamps.maddpg.buffer import Transitions
from mamps.maddpg.config import TrainConfig, preset
from mamps.maddpg.losses import actor_loss, critic_loss, critic_targets, soft_update
from mamps.maddpg.networks import init_actors, init_critics
from mamps.maddpg.policy import load_policy_file, policy_from_actors
from mamps.maddpg.run import load_train_state, make_evaluator, train
from mamps.maddpg.train import init_state, make_iteration
from mamps.run_folder import eval_keys

TINY = dict(
    hidden_width=8,
    hidden_layers=1,
    batch_size=4,
    buffer_size=64,
    n_envs=2,
    rollout_steps=4,
    updates_per_iter=2,
    warmup_steps=0,
    total_steps=16,
    eval_episodes=2,
)


def tiny_world(n: int = 2, m: int = 0) -> CarWorld:
    return CarWorld(n_agents=n, n_obstacles=m)


def random_batch(world: CarWorld, b: int, seed: int = 0) -> Transitions:
    rng = np.random.default_rng(seed)
    n, d = world.n_agents, world.obs_dim
    f = np.float32
    return Transitions(
        obs=jnp.asarray(rng.normal(size=(b, n, d)).astype(f)),
        actions=jnp.asarray(rng.uniform(-0.7, 0.7, size=(b, n, 2)).astype(f)),
        rewards=jnp.asarray(rng.normal(size=(b, n)).astype(f)),
        next_obs=jnp.asarray(rng.normal(size=(b, n, d)).astype(f)),
    )


# ----------------------------------------------------------------------------- by hand


def np_scales(world: CarWorld) -> tuple[np.ndarray, np.ndarray]:
    """Literal transcription of the feature scales documented in CarWorld.observe."""
    w, v = world.arena_half_width, world.max_speed
    obs = [v, 1, 1, w, w, w, w] + [w, w, v, v] * (world.n_agents - 1) + [w, w] * (world.n_obstacles)
    return np.asarray(obs, np.float64), np.asarray([world.max_accel, world.max_steer])


def np_mlp(mlp: eqx.nn.MLP, i: int, x: np.ndarray) -> np.ndarray:
    """Agent i's network of a stacked ensemble (member 0 if shared), as plain numpy."""
    h = x
    for k, layer in enumerate(mlp.layers):
        member = i if layer.weight.shape[0] > 1 else 0
        w, b = (np.asarray(p[member], np.float64) for p in (layer.weight, layer.bias))
        h = h @ w.T + b
        if k < len(mlp.layers) - 1:
            h = np.maximum(h, 0)
    return h


def np_actions(actors: eqx.nn.MLP, world: CarWorld, obs: np.ndarray) -> np.ndarray:
    s_obs, s_act = np_scales(world)
    out = np.stack(
        [np.tanh(np_mlp(actors, i, obs[:, i] / s_obs)) * s_act for i in range(world.n_agents)],
        axis=1,
    )
    return out


def np_q(
    critics: eqx.nn.MLP, world: CarWorld, i: int, obs: np.ndarray, actions: np.ndarray
) -> np.ndarray:
    """Critic i sees agent i first, then the others in index order."""
    s_obs, s_act = np_scales(world)
    order = [i] + [j for j in range(world.n_agents) if j != i]
    b = obs.shape[0]
    x = np.concatenate(
        [(obs[:, order] / s_obs).reshape(b, -1), (actions[:, order] / s_act).reshape(b, -1)], -1
    )
    return np_mlp(critics, i, x)[:, 0]


@pytest.mark.slow
@pytest.mark.parametrize("share", [True, False])
def test_critic_loss_matches_numpy_transcription(share):
    world, cfg = tiny_world(3, 1), TrainConfig(**TINY, share_networks=share)
    k1, k2, k3, k4 = jax.random.split(jax.random.PRNGKey(3), 4)
    critics, t_critics = init_critics(k1, world, cfg), init_critics(k2, world, cfg)
    t_actors = init_actors(k3, world, cfg)
    batch = random_batch(world, 5)
    o, a, r, o2 = (
        np.asarray(x, np.float64) for x in (batch.obs, batch.actions, batch.rewards, batch.next_obs)
    )
    gamma = 0.9
    a2 = np_actions(t_actors, world, o2)
    want = 0.0
    for i in range(world.n_agents):
        y = r[:, i] + gamma * np_q(t_critics, world, i, o2, a2)
        want += np.mean((np_q(critics, world, i, o, a) - y) ** 2)
    y = critic_targets(t_actors, t_critics, world, batch, gamma)
    got = critic_loss(critics, y, world, batch)
    np.testing.assert_allclose(float(got), want, rtol=1e-4)
    del k4


@pytest.mark.slow
def test_critic_loss_constant_critic_by_hand():
    # A critic whose output layer is zero with bias c predicts c everywhere, so the loss is
    # sum_i mean_b (c_i - r_i - gamma c_i')^2 with c' the target critic's bias.
    world, cfg = tiny_world(2, 0), TrainConfig(**TINY, share_networks=False)
    critics = init_critics(jax.random.PRNGKey(0), world, cfg)
    last = critics.layers[-1]
    const = eqx.tree_at(
        lambda c: (c.layers[-1].weight, c.layers[-1].bias),
        critics,
        (jnp.zeros_like(last.weight), jnp.asarray([[2.0], [-1.0]])),
    )
    target = eqx.tree_at(lambda c: c.layers[-1].bias, const, jnp.asarray([[1.0], [3.0]]))
    actors = init_actors(jax.random.PRNGKey(1), world, cfg)
    batch = eqx.tree_at(
        lambda t: t.rewards, random_batch(world, 2), jnp.asarray([[0.5, 0.0], [-0.5, 1.0]])
    )
    y = critic_targets(actors, target, world, batch, gamma=0.5)
    np.testing.assert_allclose(np.asarray(y), [[1.0, 1.5], [0.0, 2.5]])
    # agent 0: ((2-1)^2 + (2-0)^2)/2 = 2.5; agent 1: ((-1-1.5)^2 + (-1-2.5)^2)/2 = 9.25
    np.testing.assert_allclose(float(critic_loss(const, y, world, batch)), 11.75, rtol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("share", [True, False])
def test_actor_loss_replaces_only_own_action(share):
    world, cfg = tiny_world(3, 0), TrainConfig(**TINY, share_networks=share)
    actors = init_actors(jax.random.PRNGKey(5), world, cfg)
    critics = init_critics(jax.random.PRNGKey(6), world, cfg)
    batch = random_batch(world, 4, seed=1)
    o, a = np.asarray(batch.obs, np.float64), np.asarray(batch.actions, np.float64)
    mu = np_actions(actors, world, o)
    want = 0.0
    for i in range(world.n_agents):
        joint = a.copy()
        joint[:, i] = mu[:, i]
        want -= np.mean(np_q(critics, world, i, o, joint))
    np.testing.assert_allclose(float(actor_loss(actors, critics, world, batch)), want, rtol=1e-4)


def test_soft_update():
    world, cfg = tiny_world(2, 0), TrainConfig(**TINY)
    online = init_actors(jax.random.PRNGKey(0), world, cfg)
    target = init_actors(jax.random.PRNGKey(1), world, cfg)
    new = soft_update(target, online, 0.25)
    arrays = [jax.tree.leaves(eqx.filter(x, eqx.is_array)) for x in (new, target, online)]
    for n, t, o in zip(*arrays, strict=True):
        np.testing.assert_allclose(
            np.asarray(n), 0.25 * np.asarray(o) + 0.75 * np.asarray(t), rtol=1e-6, atol=1e-7
        )
    same = soft_update(target, online, 1.0)
    for n, o in zip(
        *(jax.tree.leaves(eqx.filter(x, eqx.is_array)) for x in (same, online)), strict=True
    ):
        np.testing.assert_array_equal(np.asarray(n), np.asarray(o))


# ----------------------------------------------------------------------------- buffer


def _rows(start: int, k: int) -> Transitions:
    r = jnp.arange(start, start + k, dtype=jnp.float32)
    return Transitions(
        obs=jnp.broadcast_to(r[:, None, None], (k, 1, 3)),
        actions=jnp.broadcast_to(r[:, None, None], (k, 1, 2)),
        rewards=r[:, None],
        next_obs=jnp.broadcast_to(r[:, None, None], (k, 1, 3)),
    )


def test_buffer_wraps_around():
    buf = rb.empty_buffer(5, 1, 3)
    buf = rb.push(buf, _rows(0, 3))
    assert int(buf.size) == 3 and int(buf.position) == 3
    buf = rb.push(buf, _rows(3, 4))  # rows 3, 4 fill the end; 5, 6 overwrite rows 0, 1
    assert int(buf.size) == 5 and int(buf.position) == 2
    np.testing.assert_array_equal(np.asarray(buf.data.rewards[:, 0]), [5, 6, 2, 3, 4])
    np.testing.assert_array_equal(np.asarray(buf.data.obs[:, 0, 0]), [5, 6, 2, 3, 4])


@pytest.mark.slow
def test_buffer_samples_only_filled_rows():
    buf = rb.push(rb.empty_buffer(100, 1, 3), _rows(1, 3))
    got = rb.sample(buf, jax.random.PRNGKey(0), 1000)
    assert set(np.unique(np.asarray(got.rewards))) == {1.0, 2.0, 3.0}


# ----------------------------------------------------------------------------- config


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="total_steps"):
        TrainConfig(total_steps=0)
    with pytest.raises(ValueError, match="unknown preset"):
        preset("fast", 3)
    with pytest.raises(ValueError, match="gamma"):
        TrainConfig(gamma=1.0)
    with pytest.raises(ValueError, match="batch_size"):
        TrainConfig(batch_size=10, buffer_size=5)


def test_paper_preset_has_appendix_values():
    three, four = preset("paper", 3), preset("paper", 4)
    assert (three.actor_lr, three.critic_lr, three.gamma, three.batch_size) == (
        1e-3,
        1e-3,
        0.95,
        1024,
    )
    assert (three.hidden_layers, four.hidden_layers, three.hidden_width) == (8, 10, 128)


TINY_RUN = "tiny_run"
"""The xdist_group of the tests that share `tiny_run` and its compiled trainer iteration."""


@pytest.mark.slow
@pytest.mark.xdist_group(TINY_RUN)
def test_non_finite_weights_are_flagged():
    # tiny_run's world and config: the same iteration program, compiled once for both
    world, cfg = tiny_world(2, 1), TrainConfig(**TINY)
    state = init_state(world, cfg)
    bad = eqx.tree_at(
        lambda s: s.nets.critics.layers[0].bias,
        state,
        jnp.full_like(state.nets.critics.layers[0].bias, jnp.nan),
    )
    _, metrics = make_iteration(world, cfg)(bad)
    assert bool(metrics.non_finite)


# ----------------------------------------------------------------------------- checkpoints


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> tuple[Path, CarWorld, TrainConfig]:
    out = tmp_path_factory.mktemp("run") / "tiny"
    world, cfg = tiny_world(2, 1), TrainConfig(**TINY)
    train(world, cfg, out, progress=False)
    return out, world, cfg


@pytest.mark.slow
@pytest.mark.xdist_group(TINY_RUN)
def test_policy_checkpoint_round_trip_is_bit_identical(tiny_run):
    out, world, cfg = tiny_run
    state = load_train_state(out / "checkpoint.eqx", world, cfg)
    direct = jax.jit(policy_from_actors(state.nets.actors, world))
    loaded = jax.jit(load_policy_file(out / "policy.eqx", world))
    obs = jax.vmap(world.observe)(
        jax.vmap(world.reset)(jax.random.split(jax.random.PRNGKey(9), 16))
    )
    for o in obs:
        np.testing.assert_array_equal(np.asarray(direct(o)), np.asarray(loaded(o)))


@pytest.mark.slow
@pytest.mark.xdist_group(TINY_RUN)
def test_train_checkpoint_round_trip(tiny_run, tmp_path):
    out, world, cfg = tiny_run
    state = load_train_state(out / "checkpoint.eqx", world, cfg)
    header = ckpt.Header(
        kind="train",
        world=dataclasses.asdict(world),
        train=cfg.to_json(),
        env_steps=int(state.env_steps),
        updates=int(state.updates),
    )
    again = load_train_state(ckpt.save(tmp_path / "c.eqx", state, header), world, cfg)
    for a, b in zip(
        jax.tree.leaves(eqx.filter(state, eqx.is_array)),
        jax.tree.leaves(eqx.filter(again, eqx.is_array)),
        strict=True,
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def _rewrite_header(src: Path, dst: Path, **changes) -> Path:
    line, _, data = src.read_bytes().partition(b"\n")
    meta = json.loads(line)
    meta.update(changes)
    dst.write_bytes(json.dumps(meta).encode() + b"\n" + data)
    return dst


@pytest.mark.xdist_group(TINY_RUN)
def test_checkpoint_for_another_setting_is_refused(tiny_run):
    out, _, cfg = tiny_run
    with pytest.raises(ValueError, match=r"policy.eqx.*different setting.*n_obstacles"):
        load_policy_file(out / "policy.eqx", tiny_world(2, 3))
    with pytest.raises(ValueError, match=r"checkpoint.eqx.*another trainer config.*hidden"):
        load_train_state(
            out / "checkpoint.eqx", tiny_world(2, 1), dataclasses.replace(cfg, hidden_width=16)
        )


@pytest.mark.xdist_group(TINY_RUN)
def test_corrupted_checkpoint_is_refused(tiny_run, tmp_path):
    out = tiny_run[0]
    raw = bytearray((out / "policy.eqx").read_bytes())
    raw[-3] ^= 0xFF
    bad = tmp_path / "flipped.eqx"
    bad.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match=r"flipped.eqx is corrupted"):
        load_policy_file(bad)
    cut = tmp_path / "cut.eqx"
    cut.write_bytes((out / "policy.eqx").read_bytes()[:-10])
    with pytest.raises(ValueError, match=r"cut.eqx is corrupted"):
        load_policy_file(cut)
    junk = tmp_path / "junk.eqx"
    junk.write_bytes(b"\x00\xffnot a checkpoint\n1234")
    with pytest.raises(ValueError, match=r"junk.eqx is corrupted"):
        load_policy_file(junk)
    with pytest.raises(ValueError, match=r"missing.eqx does not exist"):
        load_policy_file(tmp_path / "missing.eqx")


@pytest.mark.xdist_group(TINY_RUN)
def test_unknown_version_is_refused(tiny_run, tmp_path):
    out = tiny_run[0]
    bad = _rewrite_header(out / "policy.eqx", tmp_path / "v99.eqx", version=99)
    with pytest.raises(ValueError, match=r"v99.eqx has format version 99"):
        load_policy_file(bad)


@pytest.mark.slow
def test_shipped_policies_load_and_act():
    import mamps

    for n, m in ((3, 3), (3, 4), (4, 3), (4, 4)):
        path = Path(mamps.__file__).parent / "policies" / f"{n}a{m}o" / "policy.eqx"
        if not path.is_file():
            pytest.skip(f"{path} not shipped yet")
        world = CarWorld(n_agents=n, n_obstacles=m)
        policy = jax.jit(mamps.load_policy(n, m))
        actions = policy(world.observe(world.reset(jax.random.PRNGKey(0))))
        assert actions.shape == (n, 2) and bool(jnp.all(jnp.isfinite(actions)))
        assert bool(jnp.all(jnp.abs(actions) <= jnp.asarray([1.0, np.pi / 4]) + 1e-6))
    with pytest.raises(ValueError, match="no shipped policy"):
        mamps.load_policy(2, 2)


# ----------------------------------------------------------------------------- CLI


def _csv_steps(path: Path) -> list[int]:
    with open(path, newline="") as f:
        return [int(r["env_steps"]) for r in csv.DictReader(f)]


def _refused(capsys, args: list[str]) -> str:
    """The one-line message of a command-line refusal (status 2, no traceback)."""
    capsys.readouterr()
    with pytest.raises(SystemExit) as exited:
        main(args)
    assert exited.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("mamps: error: ") and err.count("\n") == 1, err
    return err


TRAIN_1A0O = [
    *("train", "--agents", "1", "--obstacles", "0", "--no-progress", "--eval-episodes", "2"),
    *("--hidden-width", "8", "--hidden-layers", "1", "--batch-size", "4", "--buffer-size", "64"),
    *("--n-envs", "2", "--rollout-steps", "4", "--updates-per-iter", "2", "--warmup-steps", "0"),
]
WEIGHTS = ["--collision-weight", "5", "--bonus-radius", "0.1"]
"""The two CLI training tests train the same world with the same trainer (one xdist group):
its programs compile once."""
CLI_TRAIN = pytest.mark.xdist_group("cli_train_1a0o")


@pytest.mark.slow
@CLI_TRAIN
def test_cli_train_resume_and_refusal(tmp_path, capsys):
    out = tmp_path / "cli"
    args = [*TRAIN_1A0O, *WEIGHTS, "--out", str(out)]
    main([*args, "--steps", "1024"])
    for name in (
        "config.json",
        "metrics.csv",
        "checkpoint.eqx",
        "policy.eqx",
        "best_policy.eqx",
        "curve.png",
    ):
        assert (out / name).is_file(), name
    config = json.loads((out / "config.json").read_text())
    assert config["world"]["n_agents"] == 1 and config["train"]["total_steps"] == 1024
    assert config["code"]["mamps"] == mamps.__version__ and config["code"]["jax"] == jax.__version__
    started = config["code"]
    assert "already exists" in _refused(capsys, [*args, "--steps", "1024"])
    main([*args, "--steps", "2048", "--resume"])
    config = json.loads((out / "config.json").read_text())
    assert config["code"] == started and "resumed_with" not in config  # same code resumed
    header, _ = ckpt.read_header(out / "checkpoint.eqx")
    assert header.env_steps == 2048
    steps = _csv_steps(out / "metrics.csv")
    assert steps == sorted(steps) and steps[-1] == 2048 and 1024 in steps
    # best_policy.eqx holds the earliest evaluation with the highest Pr(goal), across resumes
    with open(out / "metrics.csv", newline="") as f:
        evals = [
            (float(r["eval_pr_goal"]), -int(r["env_steps"]))
            for r in csv.DictReader(f)
            if r["eval_pr_goal"]
        ]
    assert len(evals) >= 2
    assert ckpt.read_header(out / "best_policy.eqx")[0].env_steps == -max(evals)[1]
    main([*args, "--steps", "512", "--force"])
    assert ckpt.read_header(out / "checkpoint.eqx")[0].env_steps == 512
    assert "--steps 0 is invalid" in _refused(capsys, [*args, "--steps", "0", "--force"])


@pytest.mark.slow
@CLI_TRAIN
def test_cli_reward_weights_reach_the_world_and_guard_resume(tmp_path, capsys):
    out = tmp_path / "run"
    args = [*TRAIN_1A0O, "--out", str(out), "--steps", "512"]
    main([*args, *WEIGHTS])
    world = json.loads((out / "config.json").read_text())["world"]
    assert (world["collision_weight"], world["bonus_radius"], world["bonus_weight"]) == (5, 0.1, 1)
    err = _refused(capsys, [*args, "--resume"])  # resuming needs the same world
    assert "collision_weight: file has 5.0, expected 1.0" in err
    err = _refused(capsys, [*args, "--collision-weight", "-1", "--force"])
    assert "--collision-weight -1.0 is invalid" in err
    # `mamps evaluate` takes the run folder (its best_policy.eqx) and the run's own world
    report = tmp_path / "rows.json"
    evaluate = ["evaluate", "--episodes", "3", "--json", str(report), "--force"]
    main([*evaluate, "--policy", str(out), "--methods", "none,mamps"])
    rows = json.loads(report.read_text())["rows"]
    assert [r["method"] for r in rows] == ["none", "mamps"] and rows[0]["agents"] == 1
    assert rows[1]["pr_safe"] == 1.0 and rows[0]["policy"] == str(out)
    main([*evaluate, "--policy", str(out / "policy.eqx")])
    assert len(json.loads(report.read_text())["rows"]) == 3  # none, naive, mamps
    err = _refused(capsys, ["evaluate", "--policy", str(out), "--agents", "3", "--episodes", "3"])
    assert "--agents 3 contradicts" in err
    err = _refused(capsys, ["evaluate", "--policy", str(out / "missing.eqx"), "--episodes", "3"])
    assert "no such checkpoint" in err
    assert "is unknown" in _refused(capsys, ["evaluate", "--policy", "maddpgg", "--episodes", "3"])


def test_config_records_the_code_and_keeps_it_across_resumes(tmp_path, monkeypatch):
    from mamps import run_folder as run

    here = run.code_version()
    assert here["git_commit"] is None or len(here["git_commit"]) == 40
    path, world, cfg = (
        tmp_path / "config.json",
        CarWorld(n_agents=1, n_obstacles=0),
        preset("default", 1),
    )
    versions = iter([{"git_commit": "a"}, {"git_commit": "b"}, {"git_commit": "b"}])
    monkeypatch.setattr(run, "code_version", lambda: next(versions))
    run.write_config(path, world, cfg.to_json(), resume=False)
    run.write_config(path, world, cfg.to_json(), resume=True)
    run.write_config(path, world, cfg.to_json(), resume=True)
    config = json.loads(path.read_text())
    assert config["code"] == {"git_commit": "a"}
    assert config["resumed_with"] == [{"git_commit": "b"}]
    assert config["train"] == cfg.to_json() and config["world"]["n_agents"] == 1


# ----------------------------------------------------------------------------- learning


@pytest.mark.slow
def test_short_training_improves_return(tmp_path):
    world = CarWorld(n_agents=1, n_obstacles=0)
    cfg = preset(
        "default",
        1,
        n_envs=16,
        rollout_steps=4,
        updates_per_iter=8,
        warmup_steps=5_000,
        total_steps=30_000,  # the mean return rises from -549 to +35 here (+74 at 60,000)
        eval_every=30_000,
        eval_episodes=64,
    )
    evaluate = make_evaluator(world)
    keys = eval_keys(123, 64)
    before = evaluate(init_state(world, cfg).nets.actors, keys).metrics["mean_return"]
    state = train(world, cfg, tmp_path / "learn", progress=False)
    after = evaluate(state.nets.actors, keys).metrics["mean_return"]
    assert after > before + 50, (before, after)


def test_metrics_counters_are_written_as_exact_integers():
    # "%.6g" would write 1550080 as 1.55008e+06, which int() cannot read back on --resume.
    from mamps.run_folder import cell

    assert cell("env_steps", 1_550_080.0) == "1550080"
    assert cell("updates", 12_345_678.0) == "12345678"
    assert cell("wall_s", 1234.5678) == "1234.57"
    assert cell("eval_pr_goal", float("nan")) == ""
