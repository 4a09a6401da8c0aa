"""Tests of the PettingZoo adapter: PettingZoo's own API tests, spaces, parity, shield."""

from __future__ import annotations

import re
import subprocess
import sys
import warnings

import jax
import numpy as np
import pytest

pytest.importorskip("pettingzoo")

from gymnasium import spaces  # noqa: E402
from pettingzoo import ParallelEnv  # noqa: E402
from pettingzoo.test import parallel_api_test, parallel_seed_test  # noqa: E402
from pettingzoo.test.state_test import test_parallel_env as pettingzoo_state_test  # noqa: E402

from mamps import CarWorld, pettingzoo_env  # noqa: E402

AGENTS = ["agent_0", "agent_1", "agent_2"]


def test_parallel_api_test_passes() -> None:
    env = pettingzoo_env(seed=0, episode_steps=60)
    assert isinstance(env, ParallelEnv)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # PettingZoo reports API problems as warnings
        parallel_api_test(env, num_cycles=200)
    parallel_seed_test(lambda: pettingzoo_env(n_agents=2, n_obstacles=1, episode_steps=30))
    pettingzoo_state_test(env, seed=3)


def test_parallel_api_and_seed_tests_pass_with_a_shield() -> None:
    def make() -> ParallelEnv:
        return pettingzoo_env(n_agents=2, n_obstacles=1, episode_steps=30, shield="mamps")

    env = make()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        parallel_api_test(env, num_cycles=100)
    parallel_seed_test(make)
    env.reset(seed=0)
    *_, infos = env.step({a: env.action_space(a).sample() for a in env.agents})
    for info in infos.values():
        assert set(info) == {"reached", "safe", "invalid_action", "intervened", "certified"}
        assert all(type(v) is bool for v in info.values())


def test_spaces_and_reset() -> None:
    env = pettingzoo_env(n_agents=3, n_obstacles=2, seed=1)
    world = env.world
    assert env.possible_agents == AGENTS
    obs, infos = env.reset()
    assert env.agents == AGENTS and set(obs) == set(infos) == set(AGENTS)
    for agent in AGENTS:
        obs_space, act_space = env.observation_space(agent), env.action_space(agent)
        assert isinstance(obs_space, spaces.Box) and isinstance(act_space, spaces.Box)
        assert obs_space.shape == (world.obs_dim,) and obs_space.dtype == np.float32
        assert obs[agent].dtype == np.float32 and obs_space.contains(obs[agent])
        high = np.array([world.max_accel, world.max_steer], np.float32)
        np.testing.assert_array_equal(act_space.low, -high)
        np.testing.assert_array_equal(act_space.high, high)
        assert act_space.dtype == np.float32
        assert set(infos[agent]) >= {"reached", "safe", "invalid_action"}
        assert infos[agent]["safe"] is True and infos[agent]["invalid_action"] is False
    state = env.world_state
    assert np.all(state.speeds == 0)  # a stable start


@pytest.mark.slow
def test_seeded_episodes_are_reproducible() -> None:
    def run(env: ParallelEnv, seed: int | None) -> list[object]:
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(0)
        trace: list[object] = [obs]
        while env.agents:
            actions = {a: rng.uniform(-1, 1, 2).astype(np.float32) for a in env.agents}
            trace.extend(env.step(actions)[:2])
        return trace

    def same(a: list[object], b: list[object]) -> bool:
        flat_a, flat_b = jax.tree.leaves(a), jax.tree.leaves(b)
        return len(flat_a) == len(flat_b) and all(
            np.array_equal(x, y) for x, y in zip(flat_a, flat_b, strict=True)
        )

    env1 = pettingzoo_env(seed=5, episode_steps=20)
    env2 = pettingzoo_env(seed=5, episode_steps=20)
    first, second = run(env1, None), run(env1, None)
    assert same(first, run(env2, None)) and same(second, run(env2, None))
    assert not same(first, second)  # the key stream moves on between episodes
    assert same(run(env1, 9), run(env2, 9))  # reset(seed) restarts it


@pytest.mark.slow
def test_step_matches_the_world_and_truncates() -> None:
    env = pettingzoo_env(n_agents=2, n_obstacles=1, seed=2, episode_steps=5)
    world: CarWorld = env.world
    env.reset()
    for t in range(5):
        state = env.world_state
        actions = {
            "agent_0": np.array([1.0, 0.5], np.float32),
            "agent_1": np.array([-0.3, -2.0], np.float32),
        }
        obs, rewards, terms, truncs, infos = env.step(actions)
        arr = np.stack([actions["agent_0"], actions["agent_1"]])
        nxt = world.step(state, arr)
        np.testing.assert_allclose(env.world_state.agents, nxt.agents, rtol=1e-6, atol=1e-7)
        want_obs = np.asarray(world.observe(nxt))
        want_rew = np.asarray(world.reward(state, arr, nxt))
        want_safe = np.asarray(world.safe_step(state, nxt))
        for i, a in enumerate(["agent_0", "agent_1"]):
            np.testing.assert_allclose(obs[a], want_obs[i], rtol=1e-5, atol=1e-6)
            assert rewards[a] == pytest.approx(float(want_rew[i]), rel=1e-5, abs=1e-6)
            assert infos[a]["safe"] == bool(want_safe[i])
            assert infos[a]["invalid_action"] is False
            assert set(infos[a]) == {"reached", "safe", "invalid_action"}  # no shield's keys
            assert terms[a] is False
            assert truncs[a] is (t == 4)
            assert isinstance(rewards[a], float)
    assert env.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})
    env.reset()
    assert env.agents == ["agent_0", "agent_1"]


def test_invalid_and_missing_actions_become_the_backup() -> None:
    env = pettingzoo_env(seed=3)
    env.reset()
    before = env.world_state
    _, _, _, _, infos = env.step(
        {"agent_0": np.array([np.nan, 0.0]), "agent_2": np.array([1.0, np.inf])}
    )
    assert [infos[a]["invalid_action"] for a in AGENTS] == [True, True, True]
    after = env.world_state
    np.testing.assert_array_equal(after.agents, before.agents)  # at rest, braking: no motion
    _, _, _, _, infos = env.step({a: np.zeros(2) for a in AGENTS})
    assert not any(infos[a]["invalid_action"] for a in AGENTS)


def test_bad_arguments_raise() -> None:
    with pytest.raises(ValueError, match="n_agents=0"):
        pettingzoo_env(n_agents=0)
    with pytest.raises(ValueError, match="arena_half_width=1.0"):
        pettingzoo_env(n_agents=40)
    with pytest.raises(ValueError, match="render_mode='human'"):
        pettingzoo_env(render_mode="human")
    with pytest.raises(ValueError, match="seed='a'"):
        pettingzoo_env(seed="a")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="method='magic'"):
        pettingzoo_env(shield="magic")
    with pytest.raises(TypeError):
        pettingzoo_env(wheels=4)
    env = pettingzoo_env(seed=0)
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})
    env.reset()
    with pytest.raises(ValueError, match=r"action of agent_1 has shape \(3,\)"):
        env.step({"agent_1": np.zeros(3)})
    with pytest.raises(ValueError, match="agent_7"):
        env.step({"agent_7": np.zeros(2)})


def test_render_rgb_array() -> None:
    env = pettingzoo_env(seed=0, render_mode="rgb_array")
    env.reset()
    frame = env.render()
    assert isinstance(frame, np.ndarray) and frame.ndim == 3 and frame.dtype == np.uint8
    assert pettingzoo_env(seed=0).render() is None


@pytest.mark.slow
def test_importing_mamps_does_not_import_pettingzoo() -> None:
    code = (
        "import sys, mamps; mamps.pettingzoo_env; "
        "assert 'pettingzoo' not in sys.modules and 'gymnasium' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize(
    ("module", "make", "needs"),
    [
        ("pettingzoo", "pettingzoo_env", "(pettingzoo, gymnasium)"),
        ("jaxmarl", "jaxmarl_env", "(jaxmarl)"),
    ],
)
def test_an_adapter_without_its_framework_names_the_extra(monkeypatch, module, make, needs):
    import mamps.interop.jaxmarl
    import mamps.interop.pettingzoo
    from mamps.interop._transition import adapter_class

    adapter = getattr(getattr(mamps.interop, module), make)
    if module == "pettingzoo":  # with its framework: one class for every environment
        assert type(adapter(n_agents=2, n_obstacles=1)) is type(adapter(n_agents=3, n_obstacles=0))
    adapter_class.cache_clear()  # forget the classes made with the frameworks
    # A module set to None in sys.modules raises ImportError when imported (as if absent).
    monkeypatch.setitem(sys.modules, module, None)
    for name in [m for m in sys.modules if m.startswith(module + ".")]:
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(ImportError, match=rf"{make} needs the interop extra: .*{re.escape(needs)}"):
        adapter(n_agents=2, n_obstacles=1)


def _adversarial_episode(shield: str | None) -> tuple[bool, list[bool], int]:
    """One adversarial episode; returns (ever unsafe, certified flags, interventions)."""
    from mamps.baselines import adversarial_policy

    env = pettingzoo_env(n_agents=3, n_obstacles=3, seed=0, shield=shield, episode_steps=150)
    policy = jax.jit(adversarial_policy(env.world))
    env.reset()
    unsafe, certified, interventions = False, [], 0
    key = jax.random.key(0)
    while env.agents:
        proposed = np.asarray(policy(env.world_state, key))
        actions = {a: proposed[i] for i, a in enumerate(env.agents)}
        *_, infos = env.step(actions)
        unsafe |= not all(infos[a]["safe"] for a in AGENTS)
        if shield is not None:
            assert all(set(infos[a]) >= {"intervened", "certified"} for a in AGENTS)
            certified.append(all(infos[a]["certified"] for a in AGENTS))
            interventions += sum(infos[a]["intervened"] for a in AGENTS)
    return unsafe, certified, interventions


@pytest.mark.slow
def test_shield_stops_an_adversarial_policy_from_colliding() -> None:
    pytest.importorskip("mamps.shield")
    unsafe, _, _ = _adversarial_episode(None)
    assert unsafe  # the policy does collide on its own
    unsafe, certified, interventions = _adversarial_episode("mamps")
    assert not unsafe and all(certified) and interventions > 0


@pytest.mark.parametrize(
    ("backup", "other"), [("brake", "swerve"), ("swerve", "brake"), ("committed", "swerve")]
)
@pytest.mark.slow
def test_shielded_env_uses_the_worlds_backup(backup: str, other: str) -> None:
    # Every step is the world's step of the shield's output, whose replaced actions are this
    # world's backup, and not the other backup's (the check can tell the two apart). The
    # committed backup reads the steering memory, which the env's buffer carries across steps.
    import dataclasses

    from mamps.baselines import adversarial_policy

    env = pettingzoo_env(seed=0, shield="mamps", episode_steps=150, backup_policy=backup)
    world: CarWorld = env.world
    assert world.backup_policy == backup
    policy = jax.jit(adversarial_policy(world))
    step = jax.jit(world.step)
    backups = {
        b: jax.jit(dataclasses.replace(world, backup_policy=b).backup) for b in (backup, other)
    }
    env.reset()
    key = jax.random.key(0)
    intervened_steps, told_apart = 0, 0
    while env.agents:
        state = env.world_state
        proposed = np.asarray(policy(state, key))
        *_, infos = env.step({a: proposed[i] for i, a in enumerate(AGENTS)})
        replaced = np.array([infos[a]["intervened"] for a in AGENTS])
        if not replaced.any():
            continue
        intervened_steps += 1
        executed = {
            b: np.where(replaced[:, None], np.asarray(f(state)), proposed)
            for b, f in backups.items()
        }
        want = np.asarray(step(state, executed[backup]).agents)
        np.testing.assert_allclose(env.world_state.agents, want, rtol=1e-6, atol=1e-6)
        told_apart += not np.allclose(np.asarray(step(state, executed[other]).agents), want)
    assert intervened_steps > 0 and told_apart > 0
    if backup == "committed":
        assert env.world_state.steer is not None
