"""The car world's exact broad phase for its straight braking backup ("brake").

Under the braking backup every car's rollout depends on its own state alone: it brakes in a
straight line. So, once per shield decision, the trajectories of both possible first actions
of every car (its proposed action or the backup) are simulated with the world's own `step`,
a sort-and-sweep over their bounding boxes finds the pairs of cars (and car-obstacle pairs)
that can come within a clearance at all, and for those pairs only the first contact step of
each of the four combinations of first actions is computed with the dense test's formula.
A recoverability check of a configuration b is then a lookup: agent i is recoverable when
it stops (speed 0) within the horizon before its first contact. This equals the shield's
generic rollout bit for bit (tests/test_broad_phase.py) and is reported incomplete (the
shield then runs its generic rollout) when the pair list would overflow its capacity.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from mamps.cars import CarState, CarWorld, _sincos
from mamps.geometry import broad_phase_slack, segment_within, sweep_pairs, within


def sweep_window(world: CarWorld) -> int:
    """Boxes after each box (in lo_x order) that the sweep compares it with.

    At a fixed density in the plane, the boxes per metre of x grow as sqrt(N + M), and so
    does the window that covers a box's neighbourhood.
    """
    return 32 + 2 * math.isqrt(world.n_agents + world.n_obstacles)


def wide_capacity(world: CarWorld) -> int:
    """Dense rows for boxes the sweep window does not cover (fast cars, crowds)."""
    return max(16, (world.n_agents + world.n_obstacles) // 32)


def pair_capacity(world: CarWorld) -> int:
    """Slots in the candidate pair list (`CarWorld.pair_capacity`, or 4 (N + M) by default)."""
    if world.pair_capacity is not None:
        return world.pair_capacity
    return 4 * (world.n_agents + world.n_obstacles)


ROW_CAPACITY = 16
"""Candidate partners kept per box by the sweep (64 per wide box); more: incomplete."""
CONTACT_CHUNK = 16
"""Rollout steps per iteration of the contact test's loop."""
PAIR_TIERS = (64, 256, 1024, 4096)
"""Pair-list sizes the contact stage is compiled for (one `lax.switch` branch each, plus
`pair_capacity`): its cost follows the pairs a state has, not the capacity."""


class Tracks(eqx.Module):
    """Both variants' trajectories; step k is the state after k steps (k = 0 .. horizon).

    Variant 0 brakes from the start; variant 1 first takes the proposed action.
    """

    x: Array  # (2, N, horizon + 1) float32: positions, car-major (rows are gathered)
    y: Array  # (2, N, horizon + 1) float32
    stop: Array  # (2, N) int32: first k >= 1 with the car at rest (horizon + 1: never)


def trajectories(world: CarWorld, state: CarState, first_actions: Array, horizon: int) -> Tracks:
    """`Tracks` for the backup (variant 0) and `first_actions` (variant 1).

    The first step is the world's `step`; the `horizon - 1` braking steps after it are its
    formula `_euler` (the shield's rollout x_0 .. x_{horizon-1} is k = 1 .. horizon).
    """
    brake = world.backup(state)
    accel, steer = brake[:, 0], brake[:, 1]

    def run(first: Array) -> tuple[Array, Array, Array]:
        start = world.step(state, first).agents
        # Braking straight keeps the heading (theta + (v / L) tan(0) dt == theta exactly), so
        # the step's sin and cos are taken once.
        sincos = _sincos(start[:, 3])

        def body(a: Array, _: None) -> tuple[Array, tuple[Array, Array, Array]]:
            nxt = world._euler(a, accel, steer, lambda _: sincos)
            return nxt, (nxt[:, 0], nxt[:, 1], nxt[:, 2])

        _, rest = jax.lax.scan(body, start, None, length=horizon - 1)  # 3 x (horizon - 1, N)
        x, y, v = (
            jnp.concatenate([state.agents[None, :, i], start[None, :, i], rest[i]]).T
            for i in range(3)
        )
        return x, y, v

    x, y, v = (jnp.stack(parts) for parts in zip(run(brake), run(first_actions), strict=True))
    return Tracks(x=x, y=y, stop=first_step(v[:, :, 1:] == 0, axis=2))


def first_step(flags: Array, axis: int) -> Array:
    """1 + the index of the first True along `axis` (len + 1 where there is none).

    A min over masked indices rather than argmax, whose variadic reduction is a slow path
    of XLA's CPU backend.
    """
    size = flags.shape[axis]
    shape = [1] * flags.ndim
    shape[axis] = size
    steps = jnp.arange(1, size + 1, dtype=jnp.int32).reshape(shape)
    return jnp.min(jnp.where(flags, steps, size + 1), axis=axis)


def first_contacts(
    world: CarWorld, x: Array, y: Array, first: Array, second: Array, need: Array
) -> Array:
    """(4, P) first contact step of each pair for each combination 2 v_first + v_second.

    `x`, `y` (2, N + M, horizon + 1) are the tracks of agents and (constant) obstacles. Pair
    p is tested up to step `need[p]` (0 for padding); a contact after it, or none, reads
    horizon + 1. The steps are tested in chunks of CONTACT_CHUNK, only as far as the
    largest `need` (the slowest car to stop among the pairs), not the whole horizon.
    """
    size, steps = first.shape[0], x.shape[-1] - 1
    clear_sq = jnp.asarray(world._clearances()[0])[second][:, None]
    chunks = -(-steps // CONTACT_CHUNK)
    pad = ((0, 0), (0, chunks * CONTACT_CHUNK - steps))
    rows = [
        [jnp.pad(track[v][index], pad, mode="edge") for track in (x, y)]
        for v in (0, 1)
        for index in (first, second)
    ]  # [v_first rows of first, v_first rows of second, v = 1 ...], each [x, y]
    step_of = jnp.arange(1, CONTACT_CHUNK + 1, dtype=jnp.int32)[None]
    last = jnp.max(need)

    def chunk(c: tuple[Array, Array]) -> tuple[Array, Array]:
        start, found = c
        k = start + step_of  # (1, chunk): the steps tested
        out = []
        for v_first in (0, 1):
            for v_second in (0, 1):
                (xa, ya), (xb, yb) = rows[2 * v_first], rows[2 * v_second + 1]
                rx, ry = (
                    jax.lax.dynamic_slice_in_dim(a, start, CONTACT_CHUNK + 1, axis=1)
                    - jax.lax.dynamic_slice_in_dim(b, start, CONTACT_CHUNK + 1, axis=1)
                    for a, b in ((xa, xb), (ya, yb))
                )  # the dense test's p_i - q_j
                if world.safety == "swept":
                    hit = segment_within(rx[:, :-1], ry[:, :-1], rx[:, 1:], ry[:, 1:], clear_sq)
                else:
                    hit = within(rx[:, 1:], ry[:, 1:], clear_sq)
                hit = hit & (k <= need[:, None])
                out.append(jnp.min(jnp.where(hit, k, steps + 1), axis=1))
        return start + CONTACT_CHUNK, jnp.minimum(found, jnp.stack(out))

    start = (jnp.asarray(0, jnp.int32), jnp.full((4, size), steps + 1, jnp.int32))
    return jax.lax.while_loop(lambda c: c[0] < last, chunk, start)[1]


def recovery_check(
    world: CarWorld, state: CarState, first_actions: Array, horizon: int
) -> tuple[Callable[[Array], Array], Array]:
    """(check, complete): `check(b)` is the shield's per-agent eta for configuration b.

    `first_actions` (N, 2) are the finite actions an agent with b_i = True executes (the
    shield has replaced non-finite proposals by the backup). `complete` is False when the
    broad phase overflowed; `check` must then not be used.
    """
    n, m = world.n_agents, world.n_obstacles
    tracks = trajectories(world, state, first_actions, horizon)
    z = jnp.broadcast_to(state.obstacles.T[None, :, :, None], (2, 2, m, horizon + 1))
    x = jnp.concatenate([tracks.x, z[:, 0]], axis=1)  # (2, N + M, horizon + 1)
    y = jnp.concatenate([tracks.y, z[:, 1]], axis=1)
    # boxes around everything each agent can pass through, in either variant
    lo = jnp.stack([jnp.min(x, axis=(0, 2)), jnp.min(y, axis=(0, 2))], axis=-1)
    hi = jnp.stack([jnp.max(x, axis=(0, 2)), jnp.max(y, axis=(0, 2))], axis=-1)
    slack = broad_phase_slack(jnp.max(jnp.abs(jnp.concatenate([lo, hi]))))
    agent_gap = jnp.float32(world.agent_clearance / 2)
    obstacle_gap = jnp.float32(world.obstacle_clearance - world.agent_clearance / 2)
    gap = jnp.concatenate([jnp.full(n, agent_gap), jnp.full(m, obstacle_gap)]) + slack

    def allowed(a: Array, b: Array) -> Array:
        return (a < n) | (b < n)  # never two obstacles

    capacity = pair_capacity(world)
    pairs = sweep_pairs(
        lo, hi, gap, allowed, sweep_window(world), wide_capacity(world), ROW_CAPACITY, capacity
    )
    # put the agent first; a pair of agents may come twice, which the minimum absorbs
    swap = pairs.first >= n
    first = jnp.where(swap, pairs.second, pairs.first)
    second = jnp.where(swap, pairs.first, pairs.second)

    stop = jnp.concatenate([jnp.minimum(jnp.max(tracks.stop, axis=0), horizon), jnp.zeros(m, int)])
    need = jnp.where(jnp.arange(capacity) < pairs.count, jnp.maximum(stop[first], stop[second]), 0)
    tiers = sorted({t for t in PAIR_TIERS if t < capacity} | {capacity})

    def tier(size: int) -> Callable[[], Array]:
        def contacts() -> Array:
            found = first_contacts(world, x, y, first[:size], second[:size], need[:size])
            return jnp.pad(found, ((0, 0), (0, capacity - size)), constant_values=horizon + 1)

        return contacts

    which = jnp.searchsorted(jnp.asarray(tiers), pairs.count)
    contact = jax.lax.switch(jnp.minimum(which, len(tiers) - 1), [tier(t) for t in tiers])

    def check(use_learned: Array) -> Array:
        b = jnp.concatenate([use_learned, jnp.zeros(m, bool)]).astype(jnp.int32)
        combo = 2 * b[first] + b[second]
        at = jnp.take_along_axis(contact, combo[None], axis=0)[0]
        never = jnp.full(n + m, horizon + 1, jnp.int32)
        hit = never.at[first].min(at).at[second].min(at)[:n]
        own_stop = jnp.where(use_learned, tracks.stop[1], tracks.stop[0])
        return (own_stop <= horizon) & (hit > own_stop)

    return check, pairs.complete
