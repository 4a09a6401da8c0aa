"""The unicycle swarm example (examples/unicycle_swarm.py): its closed forms, its step, exact
rest under its backup, `check_system`, and Theorem 1 as a property of shielded episodes.

Small worlds, one compiled program per idea: the Theorem 1 test runs every policy in one
vmapped program (`lax.switch` on the policy's index).
"""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mamps

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def _load():  # type: ignore[no-untyped-def]
    spec = importlib.util.spec_from_file_location("unicycle_swarm", EXAMPLES / "unicycle_swarm.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["unicycle_swarm"] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


us = _load()
SMALL = us.UnicycleSwarm(n_agents=6, n_obstacles=4, area=2.0)


def box_distance(p: np.ndarray, half: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.maximum(np.abs(p) - half, 0.0), axis=-1)


@pytest.mark.slow
def test_segment_box_distance_is_the_sampled_minimum() -> None:
    rng = np.random.default_rng(1)
    k = 4000
    half = rng.uniform(0.05, 0.25, (k, 2)).astype(np.float32)
    p0 = rng.uniform(-0.6, 0.6, (k, 2)).astype(np.float32)
    p1 = (p0 + rng.uniform(-0.5, 0.5, (k, 2))).astype(np.float32)
    p1[:50] = p0[:50]  # points
    p1[50:100, 1] = p0[50:100, 1]  # axis-parallel segments
    exact = np.asarray(jax.jit(us.segment_box_distance)(p0, p1, half))
    s = np.linspace(0.0, 1.0, 4001)[:, None, None]
    sampled = box_distance(p0 + s * (p1 - p0), half).min(axis=0)
    length = np.linalg.norm(p1 - p0, axis=-1)
    assert np.all(exact <= sampled + 1e-6)  # never more than a point of the segment
    assert np.all(sampled - exact <= length / 4000 + 1e-6)  # and as close as the sampling
    crossing = sampled == 0
    assert crossing.sum() > 200 and np.all(exact[crossing] == 0)


def test_segment_point_distance_is_the_sampled_minimum() -> None:
    rng = np.random.default_rng(2)
    a, d, q = (rng.uniform(-1, 1, (2000, 2)).astype(np.float32) for _ in range(3))
    d[:20] = 0
    exact = np.asarray(us.segment_point_distance(a, d, q))
    s = np.linspace(0.0, 1.0, 4001)[:, None, None]
    sampled = np.linalg.norm(a + s * d - q, axis=-1).min(axis=0)
    assert np.all(np.abs(sampled - exact) <= np.linalg.norm(d, axis=-1) / 4000 + 1e-6)


def test_one_step_by_hand() -> None:
    world = us.UnicycleSwarm(n_agents=2, n_obstacles=0, area=2.0)
    state = us.SwarmState(
        agents=jnp.asarray([[0.5, 0.5, math.pi / 3, 0.5], [1.5, 1.5, -1.0, -0.8]], jnp.float32),
        goals=jnp.zeros((2, 2)),
        obstacles=jnp.zeros((0, 5)),
    )
    nxt = world.step(state, jnp.asarray([[0.5, 1.0], [7.0, -9.0]]))  # the second is clipped
    want = [
        [0.5 + 0.5 * 0.5 * 0.03, 0.5 + 0.5 * math.sqrt(3) / 2 * 0.03, math.pi / 3 + 0.3, 0.53],
        [1.5 - 0.8 * math.cos(-1.0) * 0.03, 1.5 - 0.8 * math.sin(-1.0) * 0.03, -1.0 + 1.8, -0.8],
    ]
    np.testing.assert_allclose(np.asarray(nxt.agents), want, rtol=1e-6, atol=1e-7)
    # braking past zero stops exactly at rest; from rest it accelerates
    slow = state.agents.at[:, 3].set(jnp.asarray([0.05, -0.02]))
    stopped = world.step(
        us.SwarmState(slow, state.goals, state.obstacles), jnp.asarray([[0, -3.0], [0, 1.0]])
    )
    assert np.all(np.asarray(stopped.agents[:, 3]) == 0)


def moving_states(world, count: int, seed: int):  # type: ignore[no-untyped-def]
    """Resets (at rest), the same at random speeds, and at the speed limits (one batch)."""
    keys = jax.random.split(jax.random.key(seed), count)
    starts = jax.vmap(world.reset)(keys)
    v = jax.random.uniform(keys[0], (count, world.n_agents), minval=-1, maxval=1)
    moving = starts.agents.at[..., 3].set(world.max_speed * v)
    limits = starts.agents.at[..., 3].set(world.max_speed * jnp.where(v < 0, -1.0, 1.0))
    agents = jnp.concatenate([starts.agents, moving, limits])
    tile = lambda a: jnp.concatenate([a, a, a])  # noqa: E731
    return us.SwarmState(agents=agents, goals=tile(starts.goals), obstacles=tile(starts.obstacles))


@pytest.mark.slow
def test_backup_rests_exactly_within_the_horizon_and_check_system_passes() -> None:
    states = moving_states(SMALL, 32, 0)
    assert bool(jnp.all(jax.vmap(SMALL.stable)(jax.tree.map(lambda a: a[:32], states))))
    step = jax.jit(jax.vmap(lambda s: SMALL.step(s, SMALL.backup(s))))
    x = states
    for _ in range(SMALL.recovery_horizon - 1):
        x = step(x)
    assert bool(jnp.all(x.agents[..., 3] == 0))  # every robot at exactly v = 0
    again = step(x)
    assert bool(jnp.all(again.agents == x.agents))  # and it stays where it is, bit for bit
    assert mamps.check_system(SMALL, states) == {"states": 96, "agent_states": 576}


@pytest.mark.slow
def test_backup_brakes_and_turns_along_the_obstacle_keeping_it_on_the_right() -> None:
    world = us.UnicycleSwarm(n_agents=2, n_obstacles=1, area=2.0)
    box = jnp.asarray([[1.0, 1.0, 0.1, 0.3, 0.0]], jnp.float32)  # face at x = 0.9
    agents = jnp.asarray([[0.7, 1.0, 0.0, 0.5], [1.0, 0.3, math.pi / 2, -0.4]], jnp.float32)
    # robot 0 drives at the face (+x); robot 1 reverses away from the box (nothing ahead)
    state = us.SwarmState(agents=agents, goals=jnp.zeros((2, 2)), obstacles=box)
    actions = np.asarray(world.backup(state))
    turned = agents[0, 2] + world.turn_gain * actions[0, 0] * world.dt
    # the motion turns left, to pi/2 + away_angle (the box then on its right), as far as one
    # step's turn (turn_gain max_action dt = 1.8 rad) goes
    limit = world.turn_gain * world.max_action * world.dt
    want = min(math.pi / 2 + world.away_angle, limit)
    assert abs(float(turned) - want) < 1e-5
    assert actions[0, 1] < 0 and actions[1, 1] > 0  # braking either way
    assert actions[1, 0] == 0  # nothing ahead: straight
    at_rest = state.agents.at[:, 3].set(0.0)
    np.testing.assert_array_equal(world.backup(us.SwarmState(at_rest, state.goals, box)), 0)


POLICIES = ("random", "adversarial", "nan")


@pytest.mark.slow
def test_theorem_1_shielded_episodes_never_collide() -> None:
    # From stable starts, under random, adversarial and broken (NaN/inf) policies, every
    # shielded step is safe in continuous time and every decision certified, and no NaN
    # reaches the state; the shield overrides each policy. The same program, unshielded
    # (one more vmapped flag), shows that the adversary does collide without it.
    world, steps, per_policy = SMALL, 96, 8
    shield = mamps.Shield(world, "mamps")
    acts = [lambda s, k, f=us.POLICIES[name]: f(world, s, k) for name in POLICIES]

    def one(key: jax.Array, which: jax.Array, shielded: jax.Array) -> dict[str, jax.Array]:
        def body(state, k):  # type: ignore[no-untyped-def]
            proposed = jax.lax.switch(which, acts, state, k)
            actions, info = shield(state, proposed)
            actions = jnp.where(shielded, actions, proposed)
            nxt = world.step(state, actions)
            out = {
                "unsafe": ~world.safe_step(state, nxt),
                "certified": info.certified,
                "finite": jnp.all(jnp.isfinite(nxt.agents)),
                "overridden": ~info.use_learned,
            }
            return nxt, out

        k0, k1 = jax.random.split(key)
        start = world.reset(k0)
        _, out = jax.lax.scan(body, start, jax.random.split(k1, steps))
        return {"start_stable": jnp.all(world.stable(start))} | out

    keys = jax.random.split(jax.random.key(7), per_policy * len(POLICIES) + per_policy)
    which = jnp.concatenate([jnp.repeat(jnp.arange(len(POLICIES)), per_policy),
                             jnp.ones(per_policy, int)])  # fmt: skip
    shielded = jnp.arange(len(keys)) < per_policy * len(POLICIES)
    out = jax.device_get(jax.jit(jax.vmap(one))(keys, which, shielded))
    on = np.asarray(shielded)
    assert out["start_stable"].all()
    assert not out["unsafe"][on].any()
    assert out["certified"][on].all() and out["finite"][on].all()
    for p, name in enumerate(POLICIES):
        rows = slice(p * per_policy, (p + 1) * per_policy)
        assert out["overridden"][rows].any(), name  # the shield had work to do
    assert out["unsafe"][~on].any()  # the adversary, unshielded, collides


def test_bad_sizes_are_refused() -> None:
    with pytest.raises(ValueError, match="too small"):
        us.UnicycleSwarm(n_agents=64, n_obstacles=8, area=1.0)
    with pytest.raises(ValueError, match="at least one robot"):
        us.UnicycleSwarm(n_agents=0)
