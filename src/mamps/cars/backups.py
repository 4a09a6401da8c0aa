"""The car world's backup policies, as objects behind one small protocol (`Backup`).

`CarWorld.backup_policy` names one of `BACKUPS`; the world, its shield's rollouts, the broad
phase and the slip tube ask that object what they need (its actions, how it brakes, whether
it keeps a steering memory, whether a car's rollout reads the other cars, when a disturbed
rollout can be trusted), never the name. A new backup is one class and one registry entry.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal, Protocol, runtime_checkable

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from mamps.cars import robust
from mamps.cars.clearances import in_car_frames
from mamps.cars.state import F32, CarState
from mamps.cars.trig import sincos
from mamps.geometry import broad_phase_slack, sweep_pairs

if TYPE_CHECKING:
    from mamps.cars.world import CarWorld


@runtime_checkable
class Backup(Protocol):
    """A backup policy of the car world: what the world and its shield need of it."""

    memory: bool
    """Its actions read each car's last executed backup steering (`CarState.steer`), which
    the world's states then keep."""
    per_car: bool
    """Car i's rollout under it reads car i's state alone (straight braking): the condition
    of the exact broad phase (`mamps.cars.broad_phase`)."""

    def actions(self, world: CarWorld, state: CarState) -> Array:
        """The backup's actions (N, 2) at `state`: finite and within the action limits."""
        ...

    def braking_profile(self, world: CarWorld) -> tuple[float, float]:
        """(s, f): every step brakes by max_accel dt above speed s and by f of it at or below.

        The slowest profile its steps match or beat (the brake: (0, 1)).
        """
        ...

    def stopping_bounds(self, world: CarWorld, speeds: Array) -> tuple[Array, Array]:
        """Upper bounds (N,) on the path length and on the steps to rest from `speeds`."""
        ...

    def next_memory(
        self, world: CarWorld, state: CarState, accel: Array, steer: Array
    ) -> Array | None:
        """`CarState.steer` after a step from `state` that executed (`accel`, `steer`) (N,).

        None where the backup keeps no memory (`memory` False).
        """
        ...

    def trusted(self, world: CarWorld, state: CarState) -> Array | None:
        """bool[N]: a disturbed rollout of car i from `state` is the nominal one within the slips.

        Where its actions cannot change for any position within the slips, the
        slip-inflated checks bound the rollout; None: everywhere (actions that do not read
        the positions).
        """
        ...


def brake_action(world: CarWorld) -> Array:
    """(2,) full braking, straight: the action of the brake (and of a non-finite proposal)."""
    return jnp.asarray([-world.max_accel, 0.0], F32)


def stopping_bounds(
    world: CarWorld, speeds: Array, slow_speed: float, fraction: float
) -> tuple[Array, Array]:
    """Upper bounds (N,) on the path length and on the steps to rest under a braking profile.

    The profile, which every backup step matches or beats: the speed falls by d = max_accel
    dt above s = `slow_speed` and by f d at or below it (f = `fraction`; the brake: s = 0,
    f = 1). Its Euler path from speed v (each step moves v dt, the speed at its start) sums
    to at most (max(v, s)^2 - s^2) / (2 a) + min(v, s)^2 / (2 f a) + (v + 2 d) dt / 2, in at
    most (max(v, s) - s) / d + min(v, s) / (f d) + 1 steps; a few steps are added for
    float32 rounding.
    """
    v = jnp.abs(speeds)
    a, dt = F32(world.max_accel), F32(world.dt)
    d = a * dt
    s, f = F32(slow_speed), F32(fraction)
    hi, lo = jnp.maximum(v, s), jnp.minimum(v, s)
    reach = (hi * hi - s * s) / (2 * a) + lo * lo / (2 * f * a) + (v + 2 * d) * dt / 2
    stop_steps = ((hi - s) / d + lo / (f * d)) * F32(1.001) + 3
    return reach, stop_steps


def recovery_horizon(world: CarWorld) -> int:
    """States a backup rollout needs so that an agent at max_speed is seen at rest.

    Counted by running the float32 speed update of the backup's braking profile, so
    rounding cannot fool it; one more state is added when the profile brakes gently (f < 1),
    in case XLA's fused multiply-add rounds the gentle decrement down.
    """
    slow_speed, fraction = world.backup_object.braking_profile(world)
    v, steps = np.float32(world.max_speed), 0
    dt = np.float32(world.dt)
    full = np.float32(-world.max_accel) * dt
    gentle = np.float32(-world.max_accel * fraction) * dt
    slow = fraction < 1
    while v > 0:
        dv = gentle if slow and v <= np.float32(slow_speed) else full
        v = np.clip(v + dv, np.float32(0), np.float32(world.max_speed))
        steps += 1
    return steps + 1 + int(slow)


class Brake:
    """The paper's backup: full braking, zero steering."""

    memory = False
    per_car = True

    def actions(self, world: CarWorld, state: CarState) -> Array:
        """Full braking, straight, for every car."""
        return jnp.broadcast_to(brake_action(world), (world.n_agents, 2))

    def braking_profile(self, world: CarWorld) -> tuple[float, float]:
        """Full braking all the way: (0, 1)."""
        return 0.0, 1.0

    def stopping_bounds(self, world: CarWorld, speeds: Array) -> tuple[Array, Array]:
        """`stopping_bounds` of full braking."""
        return stopping_bounds(world, speeds, *self.braking_profile(world))

    def next_memory(
        self, world: CarWorld, state: CarState, accel: Array, steer: Array
    ) -> Array | None:
        """No memory: the state's (None)."""
        return state.steer

    def trusted(self, world: CarWorld, state: CarState) -> Array | None:
        """None: braking straight does not read the positions."""
        return None


class Swerve:
    """Steer at full lock away from the nearest object ahead while braking.

    The steering is at its limit away from the nearest robot or obstacle centre ahead of
    the car (forward component > 0 in its own frame; turning left when it lies dead ahead),
    straight when nothing is ahead; full braking, except that a car at or below
    `swerve_slow_speed` that steers brakes at `swerve_decel_fraction` of it, turning
    further before it stops.
    """

    memory = False
    per_car = False

    def steer(self, world: CarWorld, state: CarState) -> Array:
        """(N,) its steering: `swerve_steer`."""
        return swerve_steer(world, state)

    def actions(self, world: CarWorld, state: CarState) -> Array:
        """The steering of `steer` with its braking (gentle while steering when slow)."""
        steer = self.steer(world, state)
        gentle = (steer != 0) & (state.speeds <= F32(world.swerve_slow_speed))
        decel = F32(world.max_accel * world.swerve_decel_fraction)
        accel = jnp.where(gentle, -decel, -F32(world.max_accel))
        return jnp.stack([accel, steer], axis=-1)

    def braking_profile(self, world: CarWorld) -> tuple[float, float]:
        """(`swerve_slow_speed`, `swerve_decel_fraction`)."""
        return world.swerve_slow_speed, world.swerve_decel_fraction

    def stopping_bounds(self, world: CarWorld, speeds: Array) -> tuple[Array, Array]:
        """`stopping_bounds` of its slowest profile, whatever it steers."""
        return stopping_bounds(world, speeds, *self.braking_profile(world))

    def next_memory(
        self, world: CarWorld, state: CarState, accel: Array, steer: Array
    ) -> Array | None:
        """No memory: the state's (None)."""
        return state.steer

    def trusted(self, world: CarWorld, state: CarState) -> Array | None:
        """Its steering is determined within the slips, or the car is clear whatever it steers."""
        return swerve_trusted(world, state)


def swerve_trusted(world: CarWorld, state: CarState) -> Array:
    """bool[N]: `Swerve.trusted`'s rule."""
    return robust.swerve_determined(world, state) | robust.clear_whatever_it_steers(world, state)


class Committed(Swerve):
    """The swerve, except that a car whose last step executed its action at full lock keeps it.

    `state.steer` = +-max_steer (the car's last step executed this backup's action, steering
    at full lock) holds that steering until the car stops: it then no longer depends on the
    positions, so a disturbed rollout can trust it where the swerve's would be uncertain.
    """

    memory = True

    def steer(self, world: CarWorld, state: CarState) -> Array:
        """The swerve's steering, or the memory's where it holds a full lock."""
        steer = super().steer(world, state)
        return jnp.where(committed(world, state), steering_memory(state), steer)

    def next_memory(self, world: CarWorld, state: CarState, accel: Array, steer: Array) -> Array:
        """The executed steering where the step executed this backup's action, else 0."""
        return jnp.where(executed_backup(world, state, accel, steer), steer, F32(0))

    def trusted(self, world: CarWorld, state: CarState) -> Array:
        """The swerve's rule, or the steering is the memory's."""
        return swerve_trusted(world, state) | committed(world, state)


class Planned(Swerve):
    """Steer as planned before the step, hold it to rest: the swerve whose rollouts are per car.

    Each step of the world writes every car's plan into the state (`CarState.steer`): a car
    that executed the learned action (anything but this backup's action at the state
    before the step) plans from that state, before anyone moves: full lock away from the
    nearest robot or obstacle centre ahead of it within `CarWorld.plan_radius` (the
    swerve's rule with a cut-off), 0 (straight) when nothing is ahead that close; a car
    that executed the backup's action keeps its plan. The backup steers the plan and
    brakes as the swerve does (gently at or below `swerve_slow_speed` while it steers).

    So the backup's action of car i is a function of car i's own speed and memory, and its
    rollout from the next state, which holds the plan all the way, depends on the car
    alone: its path is fixed by the state before the step and its own first action, which
    is what the exact broad phase needs (`per_car`). Theorem 1 holds as for any backup: the
    backup is a function of the state (the memory included), and the shield's rollout from
    the next state is exactly what executing the backup from there does, because executing
    it keeps the plan that the rollout holds.
    """

    memory = True
    per_car = True

    def plan(self, world: CarWorld, state: CarState) -> Array:
        """(N,) each car's plan from `state`: -max_steer, 0 or +max_steer (`planned_steer`)."""
        return planned_steer(world, state)

    def steer(self, world: CarWorld, state: CarState) -> Array:
        """(N,) the plan, clipped to the lock (a non-finite one: straight).

        The swerve's `actions` brake by it: gently at or below `swerve_slow_speed` while it
        steers.
        """
        memory = steering_memory(state)
        lock = F32(world.max_steer)
        return jnp.clip(jnp.where(jnp.isfinite(memory), memory, F32(0)), -lock, lock)

    def next_memory(self, world: CarWorld, state: CarState, accel: Array, steer: Array) -> Array:
        """The plan kept where the step executed this backup's action, else `plan(state)`.

        A step where every car executed it (every step of a backup rollout) skips the plan:
        one `lax.cond` (both branches run under `vmap`, with the same result).
        """
        held = executed_backup(world, state, accel, steer)
        memory = steering_memory(state)
        return jax.lax.cond(
            jnp.all(held),
            lambda: memory,
            lambda: jnp.where(held, memory, self.plan(world, state)),
        )

    def trusted(self, world: CarWorld, state: CarState) -> None:
        """None: its actions read each car's speed and plan, never the positions."""
        return None


BACKUPS: dict[str, Backup] = {
    "brake": Brake(),
    "swerve": Swerve(),
    "committed": Committed(),
    "planned": Planned(),
}
"""The backup of each `CarWorld.backup_policy` name."""
BackupName = Literal["brake", "swerve", "committed", "planned"]
BackupChoice = Literal["auto", "brake", "swerve", "committed", "planned"]
"""A `CarWorld.backup_policy`: a backup's name, or "auto" (`backup_name`)."""
BACKUP_POLICIES: tuple[str, ...] = tuple(BACKUPS)
"""The car world's backups by name (`CarWorld.backup_policy` is one of them, or "auto")."""
SWERVE_MAX_AGENTS = 64
"""`backup_policy="auto"` is the swerve up to this many cars and the planned backup beyond:
the swerve's rollouts are dense (12 ms a decision at 64 cars, growing as N^2), the planned
backup's have the exact broad phase (docs/scale.md)."""


def backup_name(choice: str, n_agents: int) -> BackupName:
    """The backup a `backup_policy` choice names in a world of `n_agents` cars."""
    if choice == "auto":
        return "swerve" if n_agents <= SWERVE_MAX_AGENTS else "planned"
    if choice not in BACKUPS:
        names = ", ".join(f'"{b}"' for b in ("auto", *BACKUP_POLICIES))
        raise ValueError(f"backup_policy={choice!r} is invalid: it must be one of {names}.")
    name: BackupName = choice  # type: ignore[assignment]
    return name


def steering_memory(state: CarState) -> Array:
    """`state.steer`, which a backup with a memory needs (a clear error if absent)."""
    if state.steer is None:
        raise ValueError(
            'backup_policy="committed" and "planned" read each car\'s steering memory from '
            "CarState.steer, and this state has none: make states with this world's "
            "reset or make_state, or pass steer= (zeros for a start) to CarState."
        )
    return jnp.asarray(state.steer, F32)


def executed_backup(world: CarWorld, state: CarState, accel: Array, steer: Array) -> Array:
    """bool[N]: the (clipped) action a step from `state` executed is `world.backup(state)`'s."""
    backup = jax.lax.stop_gradient(world.backup(state))
    return (accel == backup[:, 0]) & (steer == backup[:, 1])


def committed(world: CarWorld, state: CarState) -> Array:
    """bool[N]: car i's memory holds a full lock, which the committed backup holds.

    That is, its last step executed the backup's action, steering at full lock.
    """
    return jnp.abs(steering_memory(state)) == F32(world.max_steer)


def swerve_steer(world: CarWorld, state: CarState) -> Array:
    """(N,) steering away from the nearest object ahead: -max_steer, 0 or +max_steer.

    The nearest is the first index at the smallest distance (argmin's choice).
    """
    return steer_away(world, state, None)


PLAN_GRID_MIN_OBJECTS = 512
"""Objects (N + M) from which `planned_steer` finds the neighbours within the plan's radius
with a sort-and-sweep (`mamps.geometry.sweep_pairs`) instead of testing every pair (at the
4A4O density the two take the same time at 512 objects, and the sweep 2.4x less at 2,048)."""


def planned_steer(world: CarWorld, state: CarState) -> Array:
    """(N,) `Planned.plan`: away from the nearest object ahead within `world.plan_radius`.

    With PLAN_GRID_MIN_OBJECTS objects or more the candidates come from a sort-and-sweep over
    the positions (every pair closer than the radius along x and y is listed), and the
    every-pair test runs instead when the list overflows. Either way the plan is a
    deterministic function of the state, which is all Theorem 1 asks of a backup.
    """
    if world.n_agents + world.n_obstacles < PLAN_GRID_MIN_OBJECTS:
        return steer_away(world, state, world.plan_radius)
    return steer_away_swept(world, state, world.plan_radius)


def steer_away_swept(world: CarWorld, state: CarState, radius: float) -> Array:
    """`steer_away_listed`'s plan, or `steer_away`'s where the pair list overflowed."""
    steer, complete = steer_away_listed(world, state, radius)
    return jax.lax.cond(complete, lambda: steer, lambda: steer_away(world, state, radius))


def steer_away(world: CarWorld, state: CarState, radius: float | None) -> Array:
    """(N,) full lock away from the nearest object ahead (within `radius`: None, any distance).

    With up to 16 neighbours (N + M) one variadic reduction finds it, the side it lies on and
    whether anything is ahead (one kernel for five: a swerve rollout step at N = 4 takes
    0.48 us against 0.61 us with separate reductions); with more, plain min-reductions,
    as XLA's CPU variadic reduction is a slow scalar path on long rows (argmin costs 23x
    a braking rollout step at N = 64). Both give the same steering bit for bit.
    """
    mask, dx, dy, ahead, left = in_car_frames(world, state)
    candidate = mask & (ahead > 0)
    dist_sq = dx * dx + dy * dy
    if radius is not None:
        candidate = candidate & (dist_sq <= F32(radius) ** 2)
    dist_sq = jnp.where(candidate, dist_sq, jnp.inf)
    k = dist_sq.shape[1]

    def nearer(a: tuple[Array, ...], b: tuple[Array, ...]) -> tuple[Array, ...]:
        # (distance, index, on the left, anything ahead): the lexicographic min of
        # (distance, index) with its side, and an OR; associative and commutative.
        first = (a[0] < b[0]) | ((a[0] == b[0]) & (a[1] < b[1]))
        return (
            *(jnp.where(first, x, y) for x, y in zip(a[:3], b[:3], strict=True)),
            a[3] | b[3],
        )

    if k <= 16:
        index = jnp.broadcast_to(jnp.arange(k, dtype=jnp.int32)[None], dist_sq.shape)
        operands = jax.lax.stop_gradient((dist_sq, index, left > 0, candidate))
        init = (F32(jnp.inf), jnp.int32(k), False, False)
        _, _, on_left, any_ahead = jax.lax.reduce(operands, init, nearer, (1,))
    else:
        index = jnp.arange(k, dtype=jnp.int32)[None]
        at_min = dist_sq == jnp.min(dist_sq, axis=1, keepdims=True)
        nearest = jnp.min(jnp.where(at_min, index, k), axis=1, keepdims=True)
        on_left = jnp.sum(jnp.where(index == nearest, left, F32(0)), axis=1) > 0
        any_ahead = jnp.any(candidate, axis=1)
    away = jnp.where(on_left, -F32(world.max_steer), F32(world.max_steer))
    return jnp.where(any_ahead, away, F32(0))


PLAN_SWEEP_WINDOW = 16
"""Positions after each one (in (strip, x) order) that the plan's sort-and-sweep compares."""


def steer_away_listed(world: CarWorld, state: CarState, radius: float) -> tuple[Array, Array]:
    """(`steer_away` within `radius` over listed pairs, complete): the grid path of the plan.

    The pairs of objects closer than `radius` (plus a float32 slack) along x and along y are
    listed by `mamps.geometry.sweep_pairs` (each object's share: half of that), each
    car-car pair seen from both cars; the nearest candidate ahead of each car is then the
    same lexicographic minimum of (distance, index) as the every-pair test's, over the list.
    `complete` is False when the list overflowed (the result must then not be used).
    """
    n, m = world.n_agents, world.n_obstacles
    k = n + m
    p = state.positions
    objects = jnp.concatenate([p, state.obstacles])
    # each object's share of the cut-off, with the broad phase's float32 slack: the list
    # holds every pair within the radius, which the every-pair test's own formula then tests
    slack = broad_phase_slack(jnp.max(jnp.where(jnp.isfinite(objects), jnp.abs(objects), 0)))
    gap = jnp.full(k, F32(radius / 2)) + slack
    capacity = 4 * k

    def allowed(a: Array, b: Array) -> Array:
        return (a < n) | (b < n)  # never two obstacles

    found = sweep_pairs(
        objects, objects, gap, allowed, PLAN_SWEEP_WINDOW, max(16, k // 32), capacity, 0.0
    )
    used = jnp.arange(capacity) < found.count
    first, second = found.first, found.second
    # directed (viewer car, object): (first, second) where first is a car, and the reverse
    viewer = jnp.concatenate([first, second])
    target = jnp.concatenate([second, first])
    valid = jnp.concatenate([used, used]) & (viewer < n)
    viewer = jnp.where(valid, viewer, 0)
    target = jnp.where(valid, target, 0)
    # the every-pair test's formulas: j - i, then the car's frame
    qx = p[viewer, 0] - objects[target, 0]
    qy = p[viewer, 1] - objects[target, 1]
    dx, dy = -qx, -qy
    sin, cos = sincos(state.headings[viewer])
    ahead = cos * dx + sin * dy
    left = -sin * dx + cos * dy
    dist_sq = dx * dx + dy * dy
    candidate = valid & (ahead > 0) & (dist_sq <= F32(radius) ** 2)
    dist_sq = jnp.where(candidate, dist_sq, jnp.inf)
    nearest_sq = jnp.full(n, jnp.inf, F32).at[viewer].min(dist_sq)
    at_min = candidate & (dist_sq == nearest_sq[viewer])
    nearest = jnp.full(n, k, jnp.int32).at[viewer].min(jnp.where(at_min, target, k))
    chosen = at_min & (target == nearest[viewer])
    on_left = jnp.zeros(n, bool).at[viewer].max(chosen & (left > 0))
    away = jnp.where(on_left, -F32(world.max_steer), F32(world.max_steer))
    return jnp.where(nearest < k, away, F32(0)), found.complete
