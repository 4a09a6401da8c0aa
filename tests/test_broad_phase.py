"""The braking broad phase (mamps.cars.broad_phase) decides exactly as the dense test."""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mamps import CarState, CarWorld, Shield, ShieldInfo, check_system
from mamps.baselines import adversarial_policy, goal_policy, random_policy
from mamps.cars import broad_phase
from mamps.geometry import broad_phase_slack, sweep_pairs

MODES = ("swept", "sampled")
FIELDS = ("use_learned", "recoverable", "certified", "iterations")
STATES = {16: 500, 64: 400, 256: 100}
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
def crowded_states(n: int, count: int) -> tuple[CarState, jax.Array]:
    """(states, proposals): cars proposing goal-seeking, random or hostile actions (1.5x
    beyond the action box), shielded by MAMPS with the broad phase (swept) from random
    starts, sampled every 5 steps from step 20 on. Both safety modes are compared on them."""
    w = world(n)
    shield = Shield(w)
    goal, rand, adv = goal_policy(w), random_policy(w), adversarial_policy(w)
    steps, every = 60, 5
    episodes = -(-count // ((steps - 20) // every))

    def episode(key: jax.Array) -> tuple[CarState, jax.Array]:
        def body(s: CarState, k: jax.Array) -> tuple[CarState, tuple[CarState, jax.Array]]:
            k1, k2, k3 = jax.random.split(k, 3)
            which = jax.random.randint(k3, (n, 1), 0, 3)
            proposed = jnp.where(
                which == 0, goal(s, k1), jnp.where(which == 1, rand(s, k2), adv(s, k1))
            )
            proposed = proposed * 1.5  # beyond the action box too
            actions, _ = shield(s, proposed)
            return w.step(s, actions), (s, proposed)

        keys = jax.random.split(key, steps + 1)
        return jax.lax.scan(body, w.reset(keys[0]), keys[1:])[1]

    keys = jax.random.split(jax.random.key(n), episodes)
    out = jax.jit(lambda k: jax.lax.map(episode, k))(keys)  # compiles 1.5x faster than vmap
    return jax.tree.map(lambda x: x[:, 20:steps:every].reshape(-1, *x.shape[2:])[:count], out)


Decisions = dict[str, np.ndarray]


@functools.cache
def comparison(w: CarWorld) -> Callable[[CarState, jax.Array], tuple[Decisions, Decisions]]:
    """One compiled program per world: over a batch of states, the decisions of `w` and of
    its dense twin, and `complete` (the broad phase, not its fallback, decided)."""
    fast, slow = Shield(w), Shield(dense(w))

    def one(s: CarState, proposed: jax.Array) -> tuple[ShieldInfo, ShieldInfo, jax.Array]:
        return fast(s, proposed)[1], slow(s, proposed)[1], fast_path(w, s, proposed)

    run = jax.jit(lambda s, p: jax.lax.map(lambda a: one(*a), (s, p)))  # compiles 1.5x faster

    def compare(states: CarState, proposed: jax.Array) -> tuple[Decisions, Decisions]:
        count = proposed.shape[0]
        blocks = [
            run(*jax.tree.map(lambda x, k=k: block(x, k), (states, proposed)))
            for k in range(0, count, BLOCK)
        ]
        a, b, done = jax.tree.map(lambda *x: np.concatenate(x)[:count], *blocks)
        got = {f: getattr(a, f) for f in FIELDS} | {"complete": done}
        return got, {f: getattr(b, f) for f in FIELDS}

    return compare


BLOCK = 50
"""States per call of a comparison: every batch of a world, whatever its size, runs through the
one program compiled for a block of this many (the last block padded by repeating a state)."""


def block(x: jax.Array, start: int) -> jax.Array:
    """Rows [start, start + BLOCK) of `x`, its last row repeated past its end."""
    rows = np.minimum(np.arange(start, start + BLOCK), x.shape[0] - 1)
    return jnp.asarray(x)[rows]


def fast_path(w: CarWorld, s: CarState, proposed: jax.Array) -> jax.Array:
    """Whether the broad phase (not its dense fallback) decides at this state."""
    first = jnp.where(jnp.all(jnp.isfinite(proposed), -1)[:, None], proposed, w.backup(s))
    return broad_phase.recovery_check(w, s, first, w.recovery_horizon)[1]


def assert_same(a: Decisions, b: Decisions) -> None:
    for f in FIELDS:
        np.testing.assert_array_equal(a[f], b[f], err_msg=f)


CROWDED = {n: pytest.mark.xdist_group(f"crowded_{n}") for n in STATES}
"""Per N, the tests that share `crowded_states(n, ...)` (a program that compiles for about
10 s) and the compiled comparisons of world(n): one worker runs them, so each compiles once."""


CROWDED_CASES = [
    pytest.param(n, safety, marks=CROWDED[n])
    for n in STATES
    for safety in MODES
    if n < 256 or safety == "swept"
]
"""Both safety modes at 16 and 64 cars; at 256 (more pairs and wide rows, the same code) the
swept mode only."""


@pytest.mark.slow
@pytest.mark.parametrize(("n", "safety"), CROWDED_CASES)
def test_broad_phase_decides_as_the_dense_test_on_crowded_states(n: int, safety: str) -> None:
    states, proposed = crowded_states(n, STATES[n])
    fast, slow = comparison(world(n, safety))(states, proposed)
    assert_same(fast, slow)
    assert fast["complete"].all()  # the broad phase, not its fallback, decided
    # the states are ones where the shield has work to do
    assert 0.05 < 1 - fast["use_learned"].mean() < 0.95
    assert (fast["iterations"] >= 2).mean() > 0.2


@pytest.mark.slow
@CROWDED[64]
@pytest.mark.parametrize("safety", MODES)
def test_broad_phase_decides_as_the_dense_test_with_non_finite_proposals(safety: str) -> None:
    """NaN and infinite proposals (the shield simulates the backup for those agents and
    reports them irrecoverable where b keeps them learned): same decisions."""
    states, proposed = crowded_states(64, STATES[64])
    states, proposed = jax.tree.map(lambda x: x[: 2 * BLOCK], (states, proposed))
    broken = np.array(proposed)
    rng = np.random.default_rng(1)
    broken[rng.random(broken.shape[:2]) < 0.1] = np.nan
    broken[rng.random(broken.shape[:2]) < 0.05, 1] = np.inf
    fast, slow = comparison(world(64, safety))(states, jnp.asarray(broken))
    assert_same(fast, slow)
    assert fast["complete"].all()
    assert not fast["use_learned"][np.isnan(broken).any(-1)].any()


@functools.partial(jax.jit, static_argnums=0)
def stopping(w: CarWorld, start: CarState) -> broad_phase.Tracks:
    return broad_phase.trajectories(w, start, w.backup(start), w.recovery_horizon)


def pair_state(w: CarWorld, pair: np.ndarray) -> CarState:
    """Cars 0 and 1 as `pair` gives them; the other cars and the obstacles at rest in two rows
    far from them and 1 apart, beyond every cut-off."""
    n, m = w.n_agents, w.n_obstacles
    rest = np.zeros((n - 2, 4), np.float32)
    rest[:, 0], rest[:, 1] = -2.0 - np.arange(n - 2), 2.0
    obstacles = np.stack([2.0 + np.arange(m), np.full(m, -2.0)], -1)
    return w.make_state(np.concatenate([pair, rest]), np.zeros((n, 2)), obstacles)


@pytest.mark.slow
@pytest.mark.parametrize("safety", MODES)
@pytest.mark.parametrize("n", [pytest.param(16, marks=CROWDED[16])])
def test_pairs_at_the_edges_of_the_cut_off(n: int, safety: str) -> None:
    """Cars at rest and cars braking into each other, a float32 ulp inside and outside the
    contact distance and the broad phase's cut-off (clearance + slack), apart along x and
    along y (across the sweep's strips): same decisions. In the crowded test's world (its
    compiled comparison), the other cars and the obstacles far away."""
    w = world(n, safety)
    clear = w.agent_clearance
    slack = float(broad_phase_slack(jnp.float32(3.0)))
    states, proposals = [], []
    for gap in (clear, clear + slack):
        for ulps in (-2, -1, 0, 1, 2):
            d = float(np.float32(gap) + ulps * np.spacing(np.float32(gap)))
            for v, head in ((0.0, 0.0), (0.5, 0.0), (0.5, math.pi), (1.0, math.pi / 2)):
                for axis in (0, 1):
                    # car 0 at the origin; car 1 at distance d along the axis (after braking
                    # from v, car 1 sits where its stopping point is d from car 0)
                    pair = np.array([[0, 0, 0, 0], [d, 0, v, head]], np.float32)
                    if axis:
                        pair[1] = [0, d, v, head + math.pi / 2]
                    if v:  # start car 1 back so that it stops where it would have stood
                        tracks = stopping(w, pair_state(w, pair))
                        pair[1, 0] -= float(tracks.x[0, 1, -1] - tracks.x[0, 1, 0])
                        pair[1, 1] -= float(tracks.y[0, 1, -1] - tracks.y[0, 1, 0])
                    states.append(pair_state(w, pair))
                    proposals.append(np.tile([1.0, 0.3], (n, 1)).astype(np.float32))
    batch = jax.tree.map(lambda *x: jnp.stack(x), *states)
    fast, slow = comparison(w)(batch, jnp.asarray(np.stack(proposals)))
    assert_same(fast, slow)
    assert fast["complete"].all()
    # the pair is at the edge: car 1 is unsafe, or recoverable only on the backup, in some
    # of the states and not in others
    assert not fast["use_learned"][:, 1].all() and fast["use_learned"][:, 1].any()


@pytest.mark.slow
@CROWDED[64]
@pytest.mark.parametrize("safety", MODES)
def test_overflowing_the_pair_list_falls_back_to_the_dense_test(safety: str) -> None:
    states, proposed = crowded_states(64, STATES[64])
    few, proposed = jax.tree.map(lambda x: x[:BLOCK], (states, proposed))
    tiny = dataclasses.replace(world(64, safety), pair_capacity=3)
    fast, slow = comparison(tiny)(few, proposed)
    assert not fast["complete"].any()  # three slots never suffice here
    assert_same(fast, slow)


@pytest.mark.slow
@CROWDED[64]
def test_overflowing_the_sweep_falls_back_to_the_dense_test() -> None:
    """Every car fast and crowded: the wide rows overflow; decisions stay exact."""
    w, count = world(64), BLOCK
    starts = jax.vmap(w.reset)(jax.random.split(jax.random.key(3), count))
    states = eqx.tree_at(lambda s: s.agents, starts, starts.agents.at[..., 2].set(w.max_speed))
    fast, slow = comparison(w)(states, jnp.ones((count, 64, 2)))
    assert not fast["complete"].any()
    assert_same(fast, slow)


@pytest.mark.slow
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


def overlapping(lo: np.ndarray, hi: np.ndarray, gap: np.ndarray) -> set[frozenset[int]]:
    """The candidate pairs by brute force."""
    g = gap[:, None] + gap[None]
    near = (
        (lo[None, :, 0] - hi[:, None, 0] < g)
        & (lo[:, None, 0] - hi[None, :, 0] < g)
        & (lo[None, :, 1] - hi[:, None, 1] < g)
        & (lo[:, None, 1] - hi[None, :, 1] < g)
    )
    return {frozenset((int(a), int(b))) for a, b in zip(*np.nonzero(near), strict=True) if a != b}


@functools.partial(jax.jit, static_argnums=(3, 4))
def sweep(lo: jax.Array, hi: jax.Array, gap: jax.Array, window: int, wide: int, short: jax.Array):
    # `short` (sweep_pairs' short_height) traced: both values below share a compiled program
    return sweep_pairs(lo, hi, gap, lambda a, b: a != b, window, wide, 4000, short)


@pytest.mark.parametrize("short", [0.0, 1.0])
@pytest.mark.parametrize(
    "window",
    [
        pytest.param(4, marks=pytest.mark.xdist_group("sweep_4")),
        pytest.param(16, marks=[pytest.mark.slow, pytest.mark.xdist_group("sweep_16")]),
    ],
)
@pytest.mark.slow
def test_sweep_pairs_finds_every_overlapping_pair_once(window: int, short: float) -> None:
    """Points, small and tall boxes, a crowd, spread along x and y: the exact set of pairs,
    none twice (a short window or no short height sends boxes to the wide rows)."""
    rng = np.random.default_rng(window)
    k = 300
    lo = rng.uniform(-3, 3, (k, 2)).astype(np.float32)
    lo[:60] = rng.normal(0, 0.2, (60, 2))  # a crowd
    size = rng.exponential(0.05, (k, 2)).astype(np.float32)
    size[rng.random(k) < 0.3] = 0  # points
    size[:5] = 2.0  # a few tall and wide boxes
    hi = lo + size
    gap = rng.uniform(0.0, 0.1, k).astype(np.float32)
    short_height = jnp.float32(short)
    got = sweep(jnp.asarray(lo), jnp.asarray(hi), jnp.asarray(gap), window, 300, short_height)
    assert bool(got.complete)
    n = int(got.count)
    pairs = [
        frozenset((int(a), int(b))) for a, b in zip(got.first[:n], got.second[:n], strict=True)
    ]
    assert len(pairs) == len(set(pairs))
    assert set(pairs) == overlapping(lo, hi, gap)
    small = sweep(jnp.asarray(lo), jnp.asarray(hi), jnp.asarray(gap), window, 2, short_height)
    assert not bool(small.complete)  # five tall boxes do not fit two rows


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


@pytest.mark.slow
@CROWDED[64]
def test_check_system_compares_the_broad_phase_with_the_generic_rollout() -> None:
    w = world(64)
    states, _ = crowded_states(64, STATES[64])
    few = jax.tree.map(lambda x: x[:16], states)
    assert check_system(w, few) == {"states": 16, "agent_states": 16 * 64}
