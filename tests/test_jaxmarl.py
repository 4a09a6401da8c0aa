"""Tests of the JaxMARL adapter: vmap + scan under JaxMARL's LogWrapper, step for step
against `CarWorld.step` (unshielded) and `mamps.episode.shielded_step` (shielded)."""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mamps import CarWorld, Shield
from mamps.baselines import adversarial_policy
from mamps.episode import shielded_step
from mamps.interop.jaxmarl import jaxmarl_env

if importlib.util.find_spec("jaxmarl") is None:
    pytest.skip("jaxmarl is not installed", allow_module_level=True)

pytestmark = pytest.mark.xdist_group("jaxmarl")
"""One worker runs the module: it alone imports jaxmarl (about 5 s; the tests import it where
they use it, not at collection) and builds the module's two rollouts."""

N_AGENTS, N_OBSTACLES, EPISODE_STEPS = 3, 2, 60
ENVS, STEPS = 4, 130  # two auto-resets per environment
AGENTS = [f"agent_{i}" for i in range(N_AGENTS)]
NAN_AT = (7, 1, 2)  # (step, world, agent) that proposes a NaN action


@dataclasses.dataclass(frozen=True)
class Rollout:
    """A vmapped, scanned LogWrapper rollout, with the inputs of every step (axes T, B)."""

    env: Any
    world: CarWorld
    run: Any  # the jitted rollout program: key -> the outputs below
    prev: Any  # CarState before each step
    actions: np.ndarray  # (T, B, N, 2) proposed
    keys: np.ndarray  # (T, B, 2) step keys' data
    state: Any  # LogEnvState after each step
    obs: np.ndarray  # (T, B, N, obs_dim)
    rewards: np.ndarray  # (T, B, N)
    dones: dict[str, np.ndarray]  # (T, B) each
    infos: dict[str, np.ndarray]  # (T, B, N) each


def _rollout(shield: str | None) -> Rollout:
    env = jaxmarl_env(N_AGENTS, N_OBSTACLES, shield=shield, episode_steps=EPISODE_STEPS)
    world: CarWorld = env.world
    from jaxmarl.wrappers.baselines import LogWrapper

    logged = LogWrapper(env)
    reckless = adversarial_policy(world)  # full throttle at the nearest car: the shield acts
    nan = np.zeros((STEPS, ENVS, N_AGENTS, 1), bool)
    nan[NAN_AT] = True

    def run(key: jax.Array) -> tuple[Any, ...]:
        key_reset, key_steps = jax.random.split(key)
        _, state = jax.vmap(logged.reset)(jax.random.split(key_reset, ENVS))

        def body(state: Any, xs: tuple[jax.Array, jax.Array]) -> tuple[Any, tuple[Any, ...]]:
            key, nan = xs
            keys = jax.random.split(key, ENVS)
            prev = state.env_state
            proposed = jax.vmap(reckless)(prev, keys)
            noise = 0.5 * jax.random.normal(key, proposed.shape)
            proposed = proposed + noise * jnp.array([world.max_accel, world.max_steer])
            proposed = jnp.where(nan, jnp.nan, proposed)
            actions = {a: proposed[:, i] for i, a in enumerate(AGENTS)}
            obs, state, rewards, dones, infos = jax.vmap(logged.step)(keys, state, actions)
            stack = jnp.stack
            out = (prev, proposed, jax.random.key_data(keys), state)
            out += (stack([obs[a] for a in AGENTS], 1), stack([rewards[a] for a in AGENTS], 1))
            return state, (*out, dones, infos)

        xs = (jax.random.split(key_steps, STEPS), jnp.asarray(nan))
        return jax.lax.scan(body, state, xs)[1]

    run = jax.jit(run)
    out = jax.device_get(run(jax.random.key(0)))
    return Rollout(env, world, run, *out)


@pytest.fixture(scope="module")
def unshielded() -> Rollout:
    return _rollout(None)


@pytest.fixture(scope="module")
def shielded() -> Rollout:
    return _rollout("mamps")


def _flat(tree: Any) -> Any:
    return jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), tree)


@functools.partial(jax.jit, static_argnums=(0, 1))
def _reference(world: CarWorld, shield: Any, prev: Any, actions: Any, keys: Any) -> Any:
    """What every step should give, from the library's own functions (one program)."""
    stepped, info = jax.vmap(lambda s, a: shielded_step(world, shield, s, a))(prev, actions)
    if shield is None:  # without a shield that is the world's own step
        stepped = jax.vmap(world.step)(prev, actions)
    done = jax.vmap(world.truncated)(stepped)
    fresh = jax.vmap(lambda k: world.reset(jax.random.split(k)[1]))(keys)  # step's reset key
    pick = jax.vmap(lambda d, f, s: jax.tree.map(lambda a, b: jnp.where(d, a, b), f, s))
    nxt = pick(done, fresh, stepped)
    return {
        "next": nxt,
        "obs": jax.vmap(world.observe)(nxt),
        "reward": jax.vmap(world.reward)(prev, info.actions, stepped),
        "done": done,
        "safe": jax.vmap(world.safe_step)(prev, stepped),
        "reached": jax.vmap(world.reached)(stepped),
        "intervened": ~info.use_learned,
        "certified": jnp.repeat(info.certified[:, None], N_AGENTS, 1),
    }


def _check(r: Rollout, shield: Any) -> dict[str, np.ndarray]:
    """Every step's next state, obs, rewards, dones and infos against `_reference`."""
    keys = jax.random.wrap_key_data(_flat(r.keys))
    want = jax.device_get(_reference(r.world, shield, _flat(r.prev), _flat(r.actions), keys))
    got_next = _flat(r.state.env_state)
    for got, ref in zip(jax.tree.leaves(got_next), jax.tree.leaves(want["next"]), strict=True):
        np.testing.assert_allclose(got, ref, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(_flat(r.obs), want["obs"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(_flat(r.rewards), want["reward"], rtol=1e-5, atol=1e-5)
    done = r.dones["__all__"].reshape(-1)
    np.testing.assert_array_equal(done, want["done"])
    for a in AGENTS:
        np.testing.assert_array_equal(r.dones[a], r.dones["__all__"])
    infos = _flat(r.infos)
    np.testing.assert_array_equal(infos["safe"], want["safe"])
    np.testing.assert_array_equal(infos["reached"], want["reached"])
    invalid = np.zeros((STEPS, ENVS, N_AGENTS), bool)
    invalid[NAN_AT] = True
    np.testing.assert_array_equal(r.infos["invalid_action"], invalid)
    assert done.sum() == ENVS * (STEPS // EPISODE_STEPS)  # the episodes did end and restart
    return want


@pytest.mark.slow
def test_unshielded_env_steps_as_the_world_under_vmap_and_scan(unshielded: Rollout) -> None:
    _check(unshielded, None)
    assert set(unshielded.infos) == {"reached", "safe", "invalid_action"} | {
        "returned_episode",
        "returned_episode_returns",
        "returned_episode_lengths",
    }
    assert not unshielded.infos["safe"].all()  # the reckless policy collides on its own


@pytest.mark.slow
def test_shielded_env_steps_as_shielded_step(shielded: Rollout) -> None:
    want = _check(shielded, Shield(shielded.world, "mamps"))
    infos = _flat(shielded.infos)
    np.testing.assert_array_equal(infos["intervened"], want["intervened"])
    np.testing.assert_array_equal(infos["certified"], want["certified"])
    assert infos["intervened"].any() and not infos["intervened"].all()  # the shield acted
    assert infos["certified"].all() and infos["safe"].all()  # and nobody collided


def test_log_wrapper_sums_each_episode(unshielded: Rollout) -> None:
    r = unshielded
    done = r.dones["__all__"]  # (T, B)
    returned = r.infos["returned_episode_returns"]  # (T, B, N)
    for b in range(ENVS):
        ends = np.flatnonzero(done[:, b])
        starts = np.concatenate([[0], ends[:-1] + 1])
        for s, e in zip(starts, ends, strict=True):
            np.testing.assert_allclose(
                returned[e, b], r.rewards[s : e + 1, b].sum(0), rtol=1e-4, atol=1e-4
            )
            assert (r.infos["returned_episode_lengths"][e, b] == EPISODE_STEPS).all()
            assert r.infos["returned_episode"][e, b].all()


def test_same_key_same_rollout(shielded: Rollout) -> None:
    again = jax.device_get(shielded.run(jax.random.key(0)))
    first = (shielded.prev, shielded.actions, shielded.state, shielded.obs, shielded.infos)
    second = (again[0], again[1], again[3], again[4], again[7])
    for x, y in zip(jax.tree.leaves(first), jax.tree.leaves(second), strict=True):
        np.testing.assert_array_equal(x, y)
    other = jax.device_get(shielded.run(jax.random.key(1)))
    assert not np.array_equal(other[1], shielded.actions)


@pytest.mark.slow
def test_api_and_spaces(shielded: Rollout) -> None:
    from jaxmarl.environments import spaces
    from jaxmarl.environments.multi_agent_env import MultiAgentEnv

    env = shielded.env
    world: CarWorld = env.world
    assert isinstance(env, MultiAgentEnv)
    assert env.num_agents == N_AGENTS and env.agents == AGENTS
    assert env.agent_classes == {"car": AGENTS} and env.name == "mamps_cars"
    key = jax.random.key(0)
    for a in AGENTS:
        obs_space, act_space = env.observation_space(a), env.action_space(a)
        assert isinstance(obs_space, spaces.Box) and isinstance(act_space, spaces.Box)
        assert obs_space.shape == (world.obs_dim,) and act_space.shape == (2,)
        high = np.array([world.max_accel, world.max_steer], np.float32)
        np.testing.assert_array_equal(act_space.low, -high)
        np.testing.assert_array_equal(act_space.high, high)
        sample = act_space.sample(key)
        assert sample.dtype == jnp.float32 and bool(act_space.contains(sample))
    avail = env.get_avail_actions(jax.tree.map(lambda x: x[0, 0], shielded.prev))
    assert set(avail) == set(AGENTS) and all(bool(v.all()) for v in avail.values())


def test_bad_arguments_raise() -> None:
    with pytest.raises(ValueError, match="n_agents=0"):
        jaxmarl_env(n_agents=0)
    with pytest.raises(ValueError, match="method='magic'"):
        jaxmarl_env(shield="magic")
    with pytest.raises(TypeError):
        jaxmarl_env(wheels=4)


@pytest.mark.slow
def test_importing_the_adapter_does_not_import_jaxmarl() -> None:
    code = (
        "import sys, mamps.interop.jaxmarl as m; m.jaxmarl_env; "
        "assert 'jaxmarl' not in sys.modules and 'flax' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def _ippo_example() -> Any:
    path = Path(__file__).resolve().parent.parent / "examples" / "ippo_jaxmarl.py"
    spec = importlib.util.spec_from_file_location("ippo_jaxmarl", path)
    assert spec is not None and spec.loader is not None
    example = importlib.util.module_from_spec(spec)
    sys.modules["ippo_jaxmarl"] = example  # dataclasses look their module up
    spec.loader.exec_module(example)
    return example


@pytest.mark.slow
def test_ippo_example_smoke(capsys: pytest.CaptureFixture[str]) -> None:
    example = _ippo_example()
    args = ["--agents", "2", "--obstacles", "1", "--shield", "none", "--num-envs", "4"]
    args += ["--num-steps", "16", "--total-steps", "128", "--eval-episodes", "4"]
    args += ["--episode-steps", "20", "--hidden", "8"]
    results = example.main(args)
    assert 0.0 <= results["pr_goal"] <= 1.0 and 0.0 <= results["pr_safe"] <= 1.0
    assert "Pr(goal)" in capsys.readouterr().out


@pytest.mark.slow
def test_ippo_example_resumes_to_the_uninterrupted_result(tmp_path: Path) -> None:
    example = _ippo_example()
    args = ["--agents", "2", "--obstacles", "1", "--shield", "mamps", "--num-envs", "4"]
    args += ["--num-steps", "16", "--total-steps", "256", "--eval-episodes", "4"]
    args += ["--episode-steps", "20", "--hidden", "8", "--save-every", "1"]
    whole = example.main([*args, "--checkpoint", str(tmp_path / "whole")])
    parts = tmp_path / "parts"
    stopped = example.main([*args, "--checkpoint", str(parts), "--stop-after", "2"])
    assert stopped["updates"] == 2
    assert json.loads((parts / "progress.json").read_text())["updates"] == 2
    resumed = example.main([*args, "--checkpoint", str(parts), "--resume"])
    for key in ("pr_goal", "pr_safe", "shielded_intervention", "unshielded_pr_goal"):
        assert resumed[key] == whole[key], key
    with np.load(tmp_path / "whole" / "runner.npz") as a, np.load(parts / "runner.npz") as b:
        assert sorted(a.files) == sorted(b.files)
        for name in a.files:
            np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    with pytest.raises(ValueError, match="hidden=8, not 16"):
        example.main([*args[:-4], "--hidden", "16", "--checkpoint", str(parts), "--resume"])
    with pytest.raises(ValueError, match="no checkpoint"):
        example.main([*args, "--checkpoint", str(tmp_path / "empty"), "--resume"])
