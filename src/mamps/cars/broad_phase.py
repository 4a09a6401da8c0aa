"""The car world's exact broad phase for a backup whose rollouts are per car ("brake", "planned").

Under such a backup (`Backup.per_car`) every car's rollout from the next state depends on
its own state and first action alone: the brake brakes in a straight line, the planned
backup steers the plan it made before the step. So, once per shield decision, the
trajectories of both possible first actions of every car (its proposed action or the backup)
are simulated with the world's own `step`, a sort-and-sweep in strips over their bounding
boxes (`mamps.geometry.sweep_pairs`) finds the pairs of cars (and car-obstacle pairs) that
can come within a clearance at all, and for those pairs only the first contact step of each
combination of first actions is computed with the dense test's formula (four for two cars,
two for a car and an obstacle, which has one trajectory). A recoverability check of a
configuration b is then a lookup: agent i is recoverable when it stops (speed 0) within the
horizon before its first contact. This equals the shield's generic rollout bit for bit
(tests/test_broad_phase.py, tests/test_planned_backup.py) and is reported incomplete (the
shield then runs its generic rollout) when the pair list would overflow its capacity.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from mamps.cars import trig
from mamps.cars.backups import steering_memory
from mamps.cars.clearances import clearances
from mamps.cars.dynamics import euler
from mamps.cars.state import F32, CarState
from mamps.cars.trig import SinCos
from mamps.geometry import broad_phase_slack, segment_within, sweep_pairs, within

if TYPE_CHECKING:
    from mamps.cars.world import CarWorld

BROAD_PHASE_MIN_AGENTS = 64
"""Agents from which `broad_phase="auto"` turns the braking broad phase on."""


def wide_capacity(world: CarWorld) -> int:
    """Dense rows for boxes too tall for the sweep's strips or beyond its window.

    Those are fast cars and crowds; more of them than this: incomplete (the shield then runs
    its dense rollout, 20-40x the time at N >= 256). A row's cost follows the boxes that use
    it, so the bound is generous: one box in 8. (One in 32 sent the local policy's fast
    256-car crowd to the dense rollout: 98 ms a step against 13.5 ms, the same decisions;
    benchmarks/crowd_episode.py.)
    """
    return max(16, (world.n_agents + world.n_obstacles) // 8)


def pair_capacity(world: CarWorld) -> int:
    """Slots in the candidate pair list (`CarWorld.pair_capacity`, or 4 (N + M) by default)."""
    if world.pair_capacity is not None:
        return world.pair_capacity
    return 4 * (world.n_agents + world.n_obstacles)


SWEEP_WINDOW = 16
"""Boxes after each box (in (strip, lo_x) order) that the sweep compares it with. The
strips keep the boxes per metre of a strip independent of N at a fixed density."""
SHORT_HEIGHT = 2.0
"""Boxes up to this height (m; a car braking from about 2 m/s along y) set the height of
the sweep's strips; taller ones, where there are more than a few, are compared with every
box instead."""
CONTACT_CHUNK = 16
"""Rollout steps per iteration of the contact test's inner loop."""
TRAJECTORY_UNROLL = 4
"""Braking steps unrolled per iteration of the trajectories' inner scan (of CONTACT_CHUNK).
Against unrolling all 16 (the same decisions bit for bit), a broad-phase shield compiles
about 1 s faster (N = 64: 5.0 s against 6.0 s, N = 256: 6.0 s against 7.7 s) and a recovery
check runs in 0.87x / 0.95x / 1.00x the time at N = 64 / 256 / 1024 (interleaved calls)."""
PAIR_BLOCK = 128
"""Pairs per iteration of the contact test's outer loop: its cost follows the pairs a state
has (rounded up to a block), not the capacity of the list."""


class Tracks(eqx.Module):
    """Both variants' trajectories; step k is the state after k steps (k = 0 .. horizon).

    Variant 0 brakes from the start; variant 1 first takes the proposed action. The rows run
    on past the horizon to a whole number of CONTACT_CHUNKs (the cars at rest there).
    """

    x: Array  # (2, N, chunks * CONTACT_CHUNK + 1) float32: positions, car-major (rows are gathered)
    y: Array  # (2, N, chunks * CONTACT_CHUNK + 1) float32
    stop: Array  # (2, N) int32: first k >= 1 with the car at rest (horizon + 1: never)


def trajectories(world: CarWorld, state: CarState, first_actions: Array, horizon: int) -> Tracks:
    """`Tracks` for the backup (variant 0) and `first_actions` (variant 1).

    The first step is the world's `step` (which writes a planned backup's memory); the
    `horizon - 1` backup steps after it are its formula `dynamics.euler` with the backup's
    actions of each variant's own speed and memory (the shield's rollout x_0 .. x_{horizon-1}
    is k = 1 .. horizon), for both variants at once, CONTACT_CHUNK steps per loop iteration
    (TRAJECTORY_UNROLL of them unrolled at a time: a loop iteration costs XLA's CPU backend
    more than a step, and each unrolled step costs compile time), and only until the last
    car stops: a car at rest stays where it is, bit for bit (x + 0 cos dt == x), so the rest
    of each row repeats its last position.
    """
    backup = world.backup_object
    brake = world.backup(state)
    starts = [world.step(state, a) for a in (brake, first_actions)]
    start = jnp.stack([s.agents for s in starts])  # (2, N, 4)
    if backup.memory:  # the backup reads each variant's memory, held from its first step
        memory = jnp.stack([steering_memory(s) for s in starts])  # (2, N)

        def actions(agents: Array) -> tuple[Array, Array]:
            def one(a: Array, m: Array) -> Array:
                return backup.actions(
                    world,
                    CarState(
                        a, state.goals, state.obstacles, state.t, state.invalid_action, steer=m
                    ),
                )

            both = jax.vmap(one)(agents, memory)
            return both[..., 0], both[..., 1]

        # The steps' headings turn by at most `turn` in all, so when every start heading is
        # that far inside SINCOS_LIMIT the step's sin and cos are Cephes' polynomials
        # throughout (`trig.sincos` selects them there, bit for bit) and XLA's are skipped.
        turn = horizon * world.max_speed / world.wheelbase * math.tan(world.max_steer) * world.dt
        headings = jnp.abs(start[..., 3])
        polynomial = jnp.all(headings <= F32(max(0.0, trig.SINCOS_LIMIT - turn - 1)))
        sincos_options: tuple[SinCos, ...] = (trig.sincos, trig.sincos_poly)
    else:
        # A per-car backup without a memory is the brake: it brakes straight, which keeps
        # the heading (theta + (v / L) tan(0) dt == theta exactly), so the steps' sin and cos
        # are taken once.
        accel, steer = brake[:, 0], brake[:, 1]

        def actions(agents: Array) -> tuple[Array, Array]:
            return accel, steer

        fixed = trig.sincos(start[..., 3])

        def same(_: Array) -> tuple[Array, Array]:
            return fixed

        polynomial = jnp.asarray(False)
        sincos_options = (same,)

    never = horizon + 1
    chunks = max(1, -(-(horizon - 1) // CONTACT_CHUNK))  # of the steps k = 2 .. horizon

    class Loop(eqx.Module):
        chunk: Array  # () int32: chunks done
        agents: Array  # (2, N, 4): the state after the last step done
        stop: Array  # (2, N) int32
        x: Array  # (chunks, CONTACT_CHUNK, 2, N): positions at k = 2 + CONTACT_CHUNK c + j
        y: Array  # (chunks, CONTACT_CHUNK, 2, N)

    def moving(c: Loop) -> Array:
        return (c.chunk < chunks) & jnp.any(c.stop == never)

    def body(c: Loop, sincos: SinCos) -> Loop:
        def step(carry: tuple[Array, Array], j: Array) -> tuple[tuple[Array, Array], Array]:
            agents, stop = carry
            nxt = euler(world, agents, *actions(agents), sincos)
            k = 2 + CONTACT_CHUNK * c.chunk + j
            stop = jnp.where((stop == never) & (nxt[..., 2] == 0) & (k <= horizon), k, stop)
            return (nxt, stop), nxt[..., :2]

        steps = jnp.arange(CONTACT_CHUNK, dtype=jnp.int32)
        (agents, stop), xy = jax.lax.scan(step, (c.agents, c.stop), steps, unroll=TRAJECTORY_UNROLL)
        return Loop(
            chunk=c.chunk + 1,
            agents=agents,
            stop=stop,
            x=jax.lax.dynamic_update_index_in_dim(c.x, xy[..., 0], c.chunk, 0),
            y=jax.lax.dynamic_update_index_in_dim(c.y, xy[..., 1], c.chunk, 0),
        )

    shape = (chunks, CONTACT_CHUNK, *start.shape[:2])
    first = Loop(
        chunk=jnp.asarray(0, jnp.int32),
        agents=start,
        stop=jnp.where(start[..., 2] == 0, 1, never).astype(jnp.int32),
        x=jnp.zeros(shape),
        y=jnp.zeros(shape),
    )

    def simulate(sincos: SinCos) -> Loop:
        return jax.lax.while_loop(moving, lambda c: body(c, sincos), first)

    if len(sincos_options) == 1:
        end = simulate(sincos_options[0])
    else:
        end = jax.lax.cond(polynomial, *(lambda f=f: simulate(f) for f in reversed(sincos_options)))
    # rows of k = 0 .. CONTACT_CHUNK * ceil(horizon / CONTACT_CHUNK), as the contact test's
    # windows read them (past the horizon: the last position reached)
    length = -(-horizon // CONTACT_CHUNK) * CONTACT_CHUNK + 1
    rest = jnp.arange(chunks)[:, None, None, None] >= end.chunk

    def rows(i: int, steps: Array) -> Array:
        last = end.agents[..., i]
        steps = jnp.where(rest, last, steps).reshape(-1, *last.shape)
        extra = jnp.broadcast_to(last, (max(0, length - 2 - len(steps)), *last.shape))
        both = jnp.broadcast_to(state.agents[:, i], last.shape)
        k = jnp.concatenate([both[None], start[None, ..., i], steps, extra])[:length]
        return jnp.moveaxis(k, 0, -1)

    return Tracks(x=rows(0, end.x), y=rows(1, end.y), stop=end.stop)


class Pairs(eqx.Module):
    """Candidate pairs split by kind, each list packed to its front."""

    cars: Array  # (2, P) int32: pairs of agents (a, b)
    n_cars: Array  # () int32: slots of `cars` in use
    obstacles: Array  # (2, P) int32: (agent, obstacle index into state.obstacles)
    n_obstacles: Array  # () int32: slots of `obstacles` in use
    complete: Array  # () bool: every candidate pair is in the lists


def candidate_pairs(world: CarWorld, state: CarState, tracks: Tracks) -> Pairs:
    """The pairs of `tracks` whose boxes come within their clearance plus the slack.

    A car's box holds everything it passes through in either variant; an obstacle's is a
    point. A pair left out is farther apart than its cut-off along x or y.
    """
    n, m = world.n_agents, world.n_obstacles
    z = state.obstacles
    lo = jnp.concatenate(
        [jnp.stack([jnp.min(t, axis=(0, 2)) for t in (tracks.x, tracks.y)], -1), z]
    )
    hi = jnp.concatenate(
        [jnp.stack([jnp.max(t, axis=(0, 2)) for t in (tracks.x, tracks.y)], -1), z]
    )
    slack = broad_phase_slack(jnp.max(jnp.abs(jnp.concatenate([lo, hi]))))
    agent_gap = jnp.float32(world.agent_clearance / 2)
    obstacle_gap = jnp.float32(world.obstacle_clearance - world.agent_clearance / 2)
    gap = jnp.concatenate([jnp.full(n, agent_gap), jnp.full(m, obstacle_gap)]) + slack

    def allowed(a: Array, b: Array) -> Array:
        return (a < n) | (b < n)  # never two obstacles

    capacity = pair_capacity(world)
    found = sweep_pairs(
        lo, hi, gap, allowed, SWEEP_WINDOW, wide_capacity(world), capacity, SHORT_HEIGHT
    )
    # the agent first; a pair of agents may come twice, which the minimum of `check` absorbs
    swap = found.first >= n
    a = jnp.where(swap, found.second, found.first)
    b = jnp.where(swap, found.first, found.second)
    used = jnp.arange(capacity) < found.count
    to_cars = used & (b < n)
    slot_cars = jnp.cumsum(to_cars, dtype=jnp.int32) - 1
    slot_obstacles = jnp.arange(capacity, dtype=jnp.int32) - 1 - slot_cars  # the others before

    def pack(keep: Array, slot: Array, second: Array) -> Array:
        target = jnp.where(keep, slot, capacity)  # capacity: dropped
        out = jnp.zeros((2, capacity + 1), jnp.int32)
        return out.at[0, target].set(a).at[1, target].set(second)[:, :capacity]

    n_cars = slot_cars[-1] + 1
    return Pairs(
        cars=pack(to_cars, slot_cars, b),
        n_cars=n_cars,
        obstacles=pack(used & (b >= n), slot_obstacles, b - n),
        n_obstacles=found.count - n_cars,
        complete=found.complete,
    )


def first_contacts(
    world: CarWorld,
    rows: Callable[[Array], tuple[list[tuple[Array, Array]], list[tuple[Array, Array]]]],
    pairs: Array,
    count: Array,
    need: Array,
    clear_sq: Array,
    combinations: int,
    horizon: int,
) -> Array:
    """(combinations, P): the first contact step of each listed pair, per pair of variants.

    Combination c is v_first * len(second rows) + v_second; no contact reads horizon + 1.
    `rows(block)` gives, for a block of PAIR_BLOCK pair indices, the tracks of the first and
    second members, one (x, y) per variant, each (PAIR_BLOCK, steps + 1) or (PAIR_BLOCK, 1)
    for an obstacle. Pair p is tested up to step `need[p]`; a contact after it reads
    horizon + 1. The blocks run up to `count` pairs, and each block's steps are tested in
    chunks of CONTACT_CHUNK only as far as its largest `need` (the slowest car to stop).
    """
    size = pairs.shape[1]
    blocks = -(-size // PAIR_BLOCK)
    pad = blocks * PAIR_BLOCK - size
    pairs = jnp.pad(pairs, ((0, 0), (0, pad)))
    need = jnp.pad(jnp.where(jnp.arange(size) < count, need, 0), (0, pad))  # 0: padding
    clear_sq = jnp.pad(clear_sq, (0, pad))
    never = horizon + 1
    step_of = jnp.arange(1, CONTACT_CHUNK + 1, dtype=jnp.int32)[None]

    def block(c: tuple[Array, Array]) -> tuple[Array, Array]:
        i, found = c
        at = i * PAIR_BLOCK
        members = jax.lax.dynamic_slice_in_dim(pairs, at, PAIR_BLOCK, axis=1)
        firsts, seconds = rows(members)
        block_need = jax.lax.dynamic_slice_in_dim(need, at, PAIR_BLOCK)[:, None]
        block_clear = jax.lax.dynamic_slice_in_dim(clear_sq, at, PAIR_BLOCK)[:, None]

        def window(a: Array, start: Array) -> Array:
            if a.shape[1] == 1:
                return a
            return jax.lax.dynamic_slice_in_dim(a, start, CONTACT_CHUNK + 1, axis=1)

        def chunk(d: tuple[Array, Array]) -> tuple[Array, Array]:
            start, hits = d
            k = start + step_of  # (1, chunk): the steps tested
            out = []
            for xa, ya in firsts:
                for xb, yb in seconds:
                    # the dense test's p_i - q_j
                    rx = window(xa, start) - window(xb, start)
                    ry = window(ya, start) - window(yb, start)
                    if world.safety == "swept":
                        hit = segment_within(
                            rx[:, :-1], ry[:, :-1], rx[:, 1:], ry[:, 1:], block_clear
                        )
                    else:
                        hit = within(rx[:, 1:], ry[:, 1:], block_clear)
                    hit = hit & (k <= block_need)
                    out.append(jnp.min(jnp.where(hit, k, never), axis=1))
            return start + CONTACT_CHUNK, jnp.minimum(hits, jnp.stack(out))

        last = jnp.max(block_need)
        none = jnp.full((combinations, PAIR_BLOCK), never, jnp.int32)
        start = (jnp.asarray(0, jnp.int32), none)
        hits = jax.lax.while_loop(lambda d: d[0] < last, chunk, start)[1]
        return i + 1, jax.lax.dynamic_update_slice_in_dim(found, hits, at, axis=1)

    used = -(-count // PAIR_BLOCK)
    start = (jnp.asarray(0, jnp.int32), jnp.full((combinations, size + pad), never, jnp.int32))
    return jax.lax.while_loop(lambda c: c[0] < used, block, start)[1][:, :size]


def recovery_check(
    world: CarWorld, state: CarState, first_actions: Array, horizon: int
) -> tuple[Callable[[Array], Array], Array]:
    """(check, complete): `check(b)` is the shield's per-agent eta for configuration b.

    `first_actions` (N, 2) are the finite actions an agent with b_i = True executes (the
    shield has replaced non-finite proposals by the backup). `complete` is False when the
    broad phase overflowed; `check` must then not be used.
    """
    n = world.n_agents
    tracks = trajectories(world, state, first_actions, horizon)
    pairs = candidate_pairs(world, state, tracks)
    clear_sq = jnp.asarray(clearances(world)[0])
    stop = jnp.minimum(jnp.max(tracks.stop, axis=0), horizon)

    def track_rows(index: Array) -> list[tuple[Array, Array]]:
        return [(tracks.x[v][index], tracks.y[v][index]) for v in (0, 1)]

    def car_rows(block: Array) -> tuple[list[tuple[Array, Array]], list[tuple[Array, Array]]]:
        return track_rows(block[0]), track_rows(block[1])

    def obstacle_rows(
        block: Array,
    ) -> tuple[list[tuple[Array, Array]], list[tuple[Array, Array]]]:
        z = state.obstacles[block[1]]
        return track_rows(block[0]), [(z[:, :1], z[:, 1:])]

    cars, obstacles = pairs.cars, pairs.obstacles
    car_need = jnp.maximum(stop[cars[0]], stop[cars[1]])
    car_hits = first_contacts(
        world, car_rows, cars, pairs.n_cars, car_need, clear_sq[cars[1]], 4, horizon
    )  # (4, P): combination 2 b_a + b_b
    obstacle_hits = first_contacts(
        world,
        obstacle_rows,
        obstacles,
        pairs.n_obstacles,
        stop[obstacles[0]],
        clear_sq[n + obstacles[1]],
        2,
        horizon,
    )  # (2, P): combination b_a
    never = jnp.full((2, n), horizon + 1, jnp.int32)
    by_variant = never.at[:, obstacles[0]].min(obstacle_hits)  # (2, N): first obstacle contact

    def check(use_learned: Array) -> Array:
        b = use_learned.astype(jnp.int32)
        combo = 2 * b[cars[0]] + b[cars[1]]
        at = jnp.take_along_axis(car_hits, combo[None], axis=0)[0]
        hit = jnp.where(use_learned, by_variant[1], by_variant[0])
        hit = hit.at[cars[0]].min(at).at[cars[1]].min(at)
        own_stop = jnp.where(use_learned, tracks.stop[1], tracks.stop[0])
        return (own_stop <= horizon) & (hit > own_stop)

    return check, pairs.complete
