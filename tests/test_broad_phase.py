"""The braking broad phase (mamps.braking, mamps.geometry) decides exactly as the dense test."""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mamps import CarState, CarWorld, Shield, ShieldInfo, braking, check_system
from mamps.baselines import adversarial_policy, goal_policy, random_policy
from mamps.geometry import sliding_windows, sweep_pairs

MODES = ("swept", "sampled")
FIELDS = ("use_learned", "recoverable", "certified", "iterations")
STATES = {16: 400, 64: 400, 256: 200}
"""Mid-episode states compared per N (1,000 in all, per safety mode)."""


def world(n: int, safety: str = "swept", **kw: object) -> CarWorld:
    return CarWorld(
        n_agents=n,
        n_obstacles=n,
        arena_half_width=max(1.0, math.sqrt(n) / 2),
        backup_policy="brake",
        broad_phase="on",
        safety=safety,  # type: ignore[arg-type]
        **kw,  # type: ignore[arg-type]
    )


def dense(w: CarWorld) -> CarWorld:
    return dataclasses.replace(w, broad_phase="off")


@functools.cache
def crowded_states(
    n: int, safety: str, count: int
) -> tuple[CarState, jax.Array, dict[str, np.ndarray]]:
    """(states, proposals, decisions): cars proposing goal-seeking, random or hostile actions
    (1.5x beyond the action box), shielded by MAMPS with the broad phase from random
    starts, sampled every 5 steps from step 20 on, with the broad phase's decisions."""
    w = world(n, safety)
    shield = Shield(w)
    goal, rand, adv = goal_policy(w), random_policy(w), adversarial_policy(w)
    steps, every = 60, 5
    episodes = -(-count // ((steps - 20) // every))

    def episode(key: jax.Array) -> tuple[CarState, jax.Array, ShieldInfo]:
        def body(s: CarState, k: jax.Array) -> tuple[CarState, tuple]:
            k1, k2, k3 = jax.random.split(k, 3)
            which = jax.random.randint(k3, (n, 1), 0, 3)
            proposed = jnp.where(
                which == 0, goal(s, k1), jnp.where(which == 1, rand(s, k2), adv(s, k1))
            )
            proposed = proposed * 1.5  # beyond the action box too
            actions, info = shield(s, proposed)
            return w.step(s, actions), (s, proposed, info, fast_path(w, s, proposed))

        keys = jax.random.split(key, steps + 1)
        _, out = jax.lax.scan(body, w.reset(keys[0]), keys[1:])
        return out

    out = jax.jit(jax.vmap(episode))(jax.random.split(jax.random.key(n), episodes))
    out = jax.tree.map(lambda x: x[:, 20:steps:every].reshape(-1, *x.shape[2:])[:count], out)
    states, proposed, info, complete = out
    found = {f: np.asarray(getattr(info, f)) for f in FIELDS}
    return states, proposed, found | {"complete": np.asarray(complete)}


def decisions(w: CarWorld, states: CarState, proposed: jax.Array) -> dict[str, np.ndarray]:
    _, info = jax.jit(jax.vmap(Shield(w)))(states, proposed)
    return {f: np.asarray(getattr(info, f)) for f in FIELDS}


def fast_path(w: CarWorld, s: CarState, proposed: jax.Array) -> jax.Array:
    """Whether the broad phase (not its dense fallback) decides at this state."""
    first = jnp.where(jnp.all(jnp.isfinite(proposed), -1)[:, None], proposed, w.backup(s))
    return braking.recovery_check(w, s, first, w.recovery_horizon)[1]


def complete(w: CarWorld, states: CarState, proposed: jax.Array) -> np.ndarray:
    return np.asarray(jax.jit(jax.vmap(functools.partial(fast_path, w)))(states, proposed))


def assert_same(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    for f in FIELDS:
        np.testing.assert_array_equal(a[f], b[f], err_msg=f)


@pytest.mark.parametrize("safety", MODES)
@pytest.mark.parametrize("n", sorted(STATES))
def test_broad_phase_decides_as_the_dense_test_on_crowded_states(n: int, safety: str) -> None:
    w = world(n, safety)
    states, proposed, fast = crowded_states(n, safety, STATES[n])
    assert_same(fast, decisions(dense(w), states, proposed))
    assert fast["complete"].all()  # the broad phase, not its fallback, decided
    # the states are ones where the shield has work to do
    assert 0.05 < 1 - fast["use_learned"].mean() < 0.95
    assert (fast["iterations"] >= 2).mean() > 0.2


def pair_world(safety: str) -> CarWorld:
    return CarWorld(
        n_agents=3,
        n_obstacles=1,
        backup_policy="brake",
        broad_phase="on",
        safety=safety,  # type: ignore[arg-type]
    )


@functools.partial(jax.jit, static_argnums=0)
def stopping(w: CarWorld, start: CarState) -> braking.Tracks:
    return braking.trajectories(w, start, w.backup(start), w.recovery_horizon)


@pytest.mark.parametrize("safety", MODES)
def test_pairs_at_the_edges_of_the_cut_off(safety: str) -> None:
    """Cars at rest and cars braking into each other, a float32 ulp inside and outside the
    contact distance and the broad phase's cut-off (clearance + slack): same decisions."""
    w = pair_world(safety)
    clear = w.agent_clearance
    slack = float(braking.broad_phase_slack(jnp.float32(3.0)))
    states, proposals = [], []
    for gap in (clear, clear + slack):
        for ulps in (-2, -1, 0, 1, 2):
            d = float(np.float32(gap) + ulps * np.spacing(np.float32(gap)))
            for v, head in ((0.0, 0.0), (0.5, 0.0), (0.5, math.pi), (1.0, math.pi / 2)):
                # car 0 at the origin; car 1 at distance d along x (after braking from v, car
                # 1 sits where its stopping point is d from car 0); car 2 and the obstacle far
                agents = np.array([[0, 0, 0, 0], [d, 0, v, head], [-1.5, 1.5, 0, 0]], np.float32)
                if v:  # start car 1 back so that it stops where it would have stood
                    start = w.make_state(agents, np.zeros((3, 2)), [[1.5, -1.5]])
                    tracks = stopping(w, start)
                    agents[1, 0] -= float(tracks.x[0, 1, -1] - tracks.x[0, 1, 0])
                    agents[1, 1] -= float(tracks.y[0, 1, -1] - tracks.y[0, 1, 0])
                states.append(w.make_state(agents, np.zeros((3, 2)), [[1.5, -1.5]]))
                proposals.append(np.tile([1.0, 0.3], (3, 1)).astype(np.float32))
    batch = jax.tree.map(lambda *x: jnp.stack(x), *states)
    proposed = jnp.asarray(np.stack(proposals))
    assert_same(decisions(w, batch, proposed), decisions(dense(w), batch, proposed))
    assert complete(w, batch, proposed).all()


@pytest.mark.parametrize("safety", MODES)
def test_overflowing_the_pair_list_falls_back_to_the_dense_test(safety: str) -> None:
    base = world(64, safety)
    states, proposed, want = crowded_states(64, safety, STATES[64])
    tiny = dataclasses.replace(base, pair_capacity=3)
    assert not complete(tiny, states, proposed).any()  # three slots never suffice here
    assert_same(decisions(tiny, states, proposed), want)


def test_overflowing_the_sweep_falls_back_to_the_dense_test() -> None:
    """Every car fast and crowded: windows and wide rows overflow; decisions stay exact."""
    w = world(64)
    key = jax.random.key(3)
    starts = jax.vmap(w.reset)(jax.random.split(key, 16))
    fast = starts.agents.at[..., 2].set(w.max_speed)
    states = CarState(
        agents=fast,
        goals=starts.goals,
        obstacles=starts.obstacles,
        t=starts.t,
        invalid_action=starts.invalid_action,
    )
    proposed = jnp.ones((16, 64, 2))
    assert not complete(w, states, proposed).any()
    assert_same(decisions(w, states, proposed), decisions(dense(w), states, proposed))


@settings(max_examples=4, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1), hostility=st.floats(0.0, 1.0))
def test_theorem_1_with_the_broad_phase_at_64_cars(seed: int, hostility: float) -> None:
    """From a random stable start, any policy under MAMPS (broad phase on) is never unsafe:
    each car proposes, per step, a random action or heads at full throttle for its nearest
    neighbour (with probability `hostility`)."""
    safe = shielded_safety(jax.random.key(seed), jnp.float32(hostility))
    assert np.asarray(safe).all()


@jax.jit
def shielded_safety(key: jax.Array, hostility: jax.Array) -> jax.Array:
    w = world(64)
    shield, rand, adv = Shield(w), random_policy(w), adversarial_policy(w)

    def body(s: CarState, k: jax.Array) -> tuple[CarState, jax.Array]:
        hostile = jax.random.bernoulli(k, hostility, (w.n_agents, 1))
        actions, _ = shield(s, jnp.where(hostile, adv(s, k), rand(s, k)))
        nxt = w.step(s, actions)
        return nxt, w.safe_step(s, nxt)

    return jax.lax.scan(body, w.reset(key), jax.random.split(key, 40))[1]


def test_sweep_pairs_finds_every_overlapping_pair() -> None:
    rng = np.random.default_rng(0)
    k = 300
    lo = rng.uniform(-3, 3, (k, 2)).astype(np.float32)
    size = rng.exponential(0.05, (k, 2)).astype(np.float32)
    size[:5] = 2.0  # a few wide boxes
    hi = lo + size
    gap = rng.uniform(0.0, 0.1, k).astype(np.float32)
    got = sweep_pairs(
        jnp.asarray(lo), jnp.asarray(hi), jnp.asarray(gap), lambda a, b: a != b, 48, 300, 64, 4000
    )
    assert bool(got.complete)
    pairs = {
        frozenset((int(a), int(b)))
        for a, b in zip(got.first[: int(got.count)], got.second[: int(got.count)], strict=True)
    }
    g = gap[:, None] + gap[None]
    want = {
        frozenset((a, b))
        for a, b in zip(
            *np.nonzero(
                (lo[None, :, 0] - hi[:, None, 0] < g)
                & (lo[:, None, 0] - hi[None, :, 0] < g)
                & (lo[None, :, 1] - hi[:, None, 1] < g)
                & (lo[:, None, 1] - hi[None, :, 1] < g)
            ),
            strict=True,
        )
        if a != b
    }
    assert pairs == want
    small = sweep_pairs(
        jnp.asarray(lo), jnp.asarray(hi), jnp.asarray(gap), lambda a, b: a != b, 16, 2, 64, 4000
    )
    assert not bool(small.complete)  # five wide boxes do not fit two rows


def test_sliding_windows() -> None:
    a = jnp.arange(7)
    got = np.asarray(sliding_windows(a, 3))
    for r in range(7):
        for w in range(3):
            assert got[r, w] == min(r + 1 + w, 6)


def test_broad_phase_configuration_errors() -> None:
    with pytest.raises(ValueError, match="broad_phase"):
        CarWorld(broad_phase="on", backup_policy="swerve")
    with pytest.raises(ValueError, match="broad_phase"):
        CarWorld(broad_phase="sometimes")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="pair_capacity"):
        CarWorld(pair_capacity=0)
    assert CarWorld(
        n_agents=64, n_obstacles=4, arena_half_width=4, backup_policy="brake"
    ).uses_broad_phase
    assert not CarWorld(n_agents=64, n_obstacles=4, arena_half_width=4).uses_broad_phase
    assert not CarWorld(backup_policy="brake").uses_broad_phase


def test_check_system_compares_the_broad_phase_with_the_generic_rollout() -> None:
    w = world(64)
    states, _, _ = crowded_states(64, "swept", STATES[64])
    few = jax.tree.map(lambda x: x[:16], states)
    assert check_system(w, few) == {"states": 16, "agent_states": 16 * 64}
