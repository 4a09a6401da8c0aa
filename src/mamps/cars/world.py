"""The car world's front door: `CarWorld`, its configuration and its pure functions.

`CarWorld` is a frozen configuration whose fields carry the paper's defaults; its methods are
pure JAX functions over a frozen `CarState`, so they can be jitted, vmapped and scanned.
It implements `mamps.MultiAgentSystem`, which is all the shield sees of it. The methods
delegate to one module per concept: `dynamics` (the Euler step), `safety` and `clearances`
(contacts), `backups` (the backup policies), `robust` (the slip tube), `task` (observations
and rewards) and `broad_phase`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from mamps.cars import backups, broad_phase, dynamics, safety, task
from mamps.cars.backups import (
    BACKUP_POLICIES,
    BACKUPS,
    Backup,
    BackupChoice,
    BackupName,
    backup_name,
)
from mamps.cars.eager import compiled_when_eager
from mamps.cars.state import F32, CarState

PLACEMENT_TRIES = 256
"""Rejection-sampling tries per placed object in `reset` (each succeeds with p >= 1/2)."""
PLACEMENT_DENSITY = 0.5
"""Largest fraction of the arena that the exclusion discs may cover (checked in the config)."""


@dataclasses.dataclass(frozen=True)
class CarWorld:
    """Configuration and pure dynamics of the multi-car world (defaults: the paper's Appendix).

    Where the paper is silent the choice is ours and is documented on the field.
    """

    n_agents: int = 3
    """Number of robots N (each with its own goal)."""
    n_obstacles: int = 3
    """Number of circular obstacles M."""
    arena_half_width: float = 1.0
    """Objects are placed in [-w, w]^2 (the paper's [-1, 1]^2); nothing confines them later."""
    dt: float = 0.025
    """Euler time step in seconds."""
    wheelbase: float = 0.1
    """Bicycle-model wheelbase L in theta' = theta + v/L tan(steer) dt (not in the paper)."""
    max_accel: float = 1.0
    """Accelerations are clipped to [-max_accel, max_accel]."""
    max_steer: float = math.pi / 4
    """Steering angles are clipped to [-max_steer, max_steer] (not in the paper)."""
    max_speed: float = 3.0
    """Speeds are clipped to [0, max_speed] (the cars never reverse)."""
    robot_radius: float = 0.1
    """Robot disc radius."""
    obstacle_radius: float = 0.1
    """Obstacle disc radius."""
    goal_radius: float = 0.05
    """Goal disc radius: agent i has reached goal i when d(p_i, g_i) <= robot + goal radius."""
    margin: float = 0.02
    """Safety margin m added to every contact distance (the paper leaves its value open)."""
    safety: Literal["swept", "sampled"] = "swept"
    """"swept": no contact between two samples (closed-form closest approach on each Euler
    segment); "sampled": the paper's check at the samples only."""
    episode_steps: int = 300
    """Episode length; the step counter truncates episodes here."""
    bonus_weight: float = 1.0
    """lambda: weight of r_bonus, the indicator of being within `bonus_radius` of one's goal."""
    collision_weight: float = 1.0
    """lambda': weight of r_safe, minus the number of contacts an agent is part of."""
    bonus_radius: float = 0.15
    """epsilon in r_bonus (equal to the reach test's robot + goal radius by default)."""
    observation_frame: Literal["body", "world"] = "body"
    """Frame of the relative vectors in `observe`: "body" (the car's own: ahead, left) or
    "world" (MPE's). MADDPG learns goal reaching several times faster in the body frame."""
    observation: Literal["full", "local"] = "full"
    """What `observe` returns: "full" (every car and obstacle in index order, MADDPG's; its
    size depends on N and M) or "local" (each car's own terms, its goal, and its
    `observed_neighbours` nearest cars and nearest obstacles within `sensing_radius`, with a
    mask for empty slots: the same size at every N; `mamps.cars.task.observe_local`)."""
    observed_neighbours: int = 4
    """K of the local observation: slots for the nearest cars, and as many for the nearest
    obstacles."""
    sensing_radius: float = 1.0
    """The local observation sees cars and obstacles whose centres lie within this distance
    (m) of the car's centre; farther slots are empty (masked)."""
    backup_policy: BackupChoice = "auto"
    """The shield's backup (`backup`): "brake" is the paper's (full braking, straight);
    "swerve" steers fully away from the nearest robot or obstacle ahead while it brakes, so
    a car stops turned away from what it was about to hit instead of facing it (a car that
    cannot reverse and stops facing an obstacle can never move again). "committed" is the
    swerve, except that a car whose last step executed the backup's action at full lock
    keeps that steering until it stops (the state's `steer` remembers it; a policy's own
    full lock does not commit): its steering then no longer depends on the positions, so a
    shield assuming a slip bound (`disturbance` > 0) can trust its rollouts where the
    swerve's would be uncertain (docs/robust.md). "planned" decides the swerve's steering
    (within `plan_radius`) from the state before each step and holds it to rest (the
    state's `steer` keeps the plan), so a car's backup path depends on that car alone and
    the exact broad phase covers it: the backup for hundreds of cars (docs/scale.md). All
    stop within `recovery_horizon` and keep a car at rest at rest. The default, "auto", is
    the swerve up to 64 cars (the best liveness: docs/backups.md) and the planned backup
    beyond (`backup_name` says which); "brake" is the paper's."""
    plan_radius: float = 1.0
    """The "planned" backup steers away from the nearest object ahead within this distance
    (m) of the car's centre, and straight when there is none."""
    swerve_slow_speed: float = 1.0
    """At or below this speed the swerve, while it steers, brakes at only
    `swerve_decel_fraction` of max_accel, so that a slow car turns further before it stops."""
    swerve_decel_fraction: float = 0.25
    """Fraction of max_accel the swerve brakes with while steering at or below
    `swerve_slow_speed` (1.0: always full braking)."""
    broad_phase: Literal["auto", "on", "off"] = "auto"
    """The shield's exact broad phase for the "brake" and "planned" backups
    (`mamps.cars.broad_phase`): "on", "off" (the dense test of every pair at every rollout
    step), or "auto": on from BROAD_PHASE_MIN_AGENTS agents. The decisions are the same
    either way; "on" needs one of those backups (the swerve's rollouts depend on the other
    cars)."""
    pair_capacity: int | None = None
    """Slots of the broad phase's candidate pair list (None: 4 (N + M)). A decision whose
    pairs do not fit runs the dense test instead (never a truncated list)."""
    disturbance: float = 0.0
    """D, the bound of the disturbance model: on each step a car's position after the Euler
    update may move by any vector of length <= D v dt (v its speed at the start of the step,
    a slip of at most a fraction D of the distance travelled; a car at rest is not moved).
    0 is the exact world. A shield simulating this world certifies only what is recoverable
    for every such disturbance (`step` without a disturbance predicts the set; see `slip`);
    with the swerve, only where its steering cannot change within the slips (`safe_step`)."""

    def __post_init__(self) -> None:
        """Validate the configuration before anything is compiled."""
        _validate(self)

    # ----------------------------------------------------------------------------- sizes

    @property
    def action_dim(self) -> int:
        """Per-agent action size: [acceleration, steering]."""
        return 2

    @property
    def obs_dim(self) -> int:
        """Per-agent observation size (see `observe`)."""
        if self.observation == "local":
            return task.local_obs_dim(self.observed_neighbours)
        return 7 + 4 * (self.n_agents - 1) + 2 * self.n_obstacles

    @property
    def agent_clearance(self) -> float:
        """Smallest safe distance between two robot centres: 2 r_robot + m."""
        return 2 * self.robot_radius + self.margin

    @property
    def obstacle_clearance(self) -> float:
        """Smallest safe distance between a robot and an obstacle centre: r_robot + r_obs + m."""
        return self.robot_radius + self.obstacle_radius + self.margin

    @property
    def recovery_horizon(self) -> int:
        """States a backup rollout needs so that an agent at max_speed is seen at rest.

        Braking from max_speed takes ceil(max_speed / (max_accel dt)) Euler steps in float32
        (120 with the paper's numbers), so the rollout holds that many states plus the first
        (121). Counted by running the float32 speed update, so rounding cannot fool it. The
        swerve's slowest profile brakes fully down to `swerve_slow_speed` and then at
        `swerve_decel_fraction` (80 + 160 steps with the defaults); one more state is added
        when that fraction is below 1, in case XLA's fused multiply-add rounds the gentle
        decrement down (242 states).
        """
        return backups.recovery_horizon(self)

    @property
    def backup_name(self) -> BackupName:
        """The backup this world runs: `backup_policy`, with "auto" resolved for its size."""
        return backup_name(self.backup_policy, self.n_agents)

    @property
    def backup_object(self) -> Backup:
        """The backup this world runs (`backup_name`; `mamps.cars.backups.BACKUPS`)."""
        return BACKUPS[self.backup_name]

    # ----------------------------------------------------------------------------- states

    def make_state(self, agents: Array, goals: Array, obstacles: Array, t: int = 0) -> CarState:
        """Build a state from arrays; shapes are validated ((N,4), (N,2), (M,2))."""
        agents_np, goals_np, obstacles_np = (
            np.asarray(a, np.float32) for a in (agents, goals, obstacles)
        )
        n, m = self.n_agents, self.n_obstacles
        if obstacles_np.size == 0:  # `[]` for a world without obstacles
            obstacles_np = obstacles_np.reshape(0, 2)
        for name, arr, shape in (
            ("agents", agents_np, (n, 4)),
            ("goals", goals_np, (n, 2)),
            ("obstacles", obstacles_np, (m, 2)),
        ):
            if arr.shape != shape:
                raise ValueError(f"{name} has shape {arr.shape}; this world needs {shape}.")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{name} holds non-finite values: {arr}.")
        if np.any(agents_np[:, 2] < 0) or np.any(agents_np[:, 2] > self.max_speed):
            raise ValueError(f"speeds {agents_np[:, 2]} are outside [0, {self.max_speed}].")
        return CarState(
            agents=jnp.asarray(agents_np),
            goals=jnp.asarray(goals_np),
            obstacles=jnp.asarray(obstacles_np),
            t=jnp.asarray(t, jnp.int32),
            invalid_action=jnp.zeros(n, bool),
            steer=self.initial_steer(),
        )

    def initial_steer(self, shape: tuple[int, ...] = ()) -> Array | None:
        """`CarState.steer` of a state without history, of batch `shape`.

        Zeros (shape + (N,)) where the backup reads the steering memory
        (backup_policy="committed" or "planned"), else None.
        """
        if not self.backup_object.memory:
            return None
        return jnp.zeros((*shape, self.n_agents), F32)

    @compiled_when_eager
    def reset(self, key: Array) -> CarState:
        """A random stable start: everyone at rest, nothing overlapping, goals clear of obstacles.

        Obstacles, then agents, then goals are placed uniformly by rejection sampling against
        what is already placed. Deterministic per key; jit- and vmap-able.
        """
        return _place(self, key)

    # ----------------------------------------------------------------------------- dynamics

    @compiled_when_eager
    def step(self, state: CarState, actions: Array, disturbance: Array | None = None) -> CarState:
        """One Euler step of the kinematic bicycle; actions (N, 2) are [accel, steer].

        A non-finite action is replaced by the backup action (brake, straight) for that agent,
        and `invalid_action` of the returned state says which agents sent one. A committed
        world's step records in `steer` each car's steering where the (clipped) action it
        executed is exactly `backup(state)`'s, and 0 where it is not: only the backup
        commits, not a policy that steers at full lock. A planned world's step keeps a car's
        plan in `steer` where it executed `backup(state)`'s action, and else writes the plan
        made from `state` (`mamps.cars.backups.Planned`).

        `disturbance` (N, 2), the slip w_i of each car, is added to the positions after the
        Euler update, each scaled down to the bound D v_i dt where it is longer (a non-finite
        one counts as 0): the real, disturbed world. Without it the step is the model: the
        nominal positions, and with D > 0 each `slip` grows by the bound (the set of positions
        the car may be in), which is what the shield simulates.
        """
        return dynamics.step(self, state, actions, disturbance)

    @compiled_when_eager
    def backup(self, state: CarState) -> Array:
        """The backup policy's actions (N, 2), a function of the state alone.

        "brake" (the paper's): full braking, zero steering. "swerve": the steering at its
        limit away from the nearest robot or obstacle centre ahead of the car (forward
        component > 0 in its own frame; turning left when it lies dead ahead), straight when
        nothing is ahead; full braking, except that a car at or below `swerve_slow_speed`
        that steers brakes at `swerve_decel_fraction` of it, turning further before it
        stops. "committed": the swerve, but a car whose last step executed this backup's
        action at full lock (`state.steer` = +-max_steer) steers so again. "planned": the
        plan in `state.steer`, braking as the swerve does. The
        speed falls every step either way, and a car at rest neither moves nor turns, so
        stable agents stay stable.
        """
        return self.backup_object.actions(self, state)

    def recovers_within(self, state: CarState, steps: Array) -> Array:
        """bool[N]: the backup is sure to stop car i safely within `steps` steps from `state`.

        The shield's optional early decision (`mamps.system`), for the exact world only
        (disturbance > 0: all False); see `mamps.cars.safety.recovers_within`.
        """
        return safety.recovers_within(self, state, steps)

    # ----------------------------------------------------------------------------- safety

    @compiled_when_eager
    def safe(self, state: CarState) -> Array:
        """bool[N]: agent i is clear of every robot and obstacle at this state (X_safe^i).

        Clear means d(p_i, p_j) >= 2 r_robot + m and d(p_i, z_k) >= r_robot + r_obs + m,
        for every position within the slips (disturbance > 0): each distance exceeds the
        clearance by slip_i + slip_j (slip_i for an obstacle).
        """
        return ~jnp.any(safety.contacts(self, state), axis=1)

    @compiled_when_eager
    def safe_step(self, state: CarState, next_state: CarState) -> Array:
        """bool[N]: agent i is safe on the transition from state to next_state.

        Sampled: safe at next_state. Swept: safe at every instant of the straight,
        constant-velocity Euler segments between the two states (closed-form closest approach).
        With slips, each segment's clearance is inflated by the larger slip of its two ends:
        a point of the segment between two true positions lies within that of the nominal
        segment's point; and a moving car counts as safe only where its backup rollout can be
        trusted within the slips (`Backup.trusted`).
        """
        return safety.safe_step(self, state, next_state)

    @compiled_when_eager
    def stable(self, state: CarState) -> Array:
        """bool[N]: agent i is at rest and safe (X_stable^i)."""
        return (state.speeds == 0) & self.safe(state)

    def agent_leaves(self, state: CarState) -> tuple[Array, Array]:
        """Per-agent arrays (the protocol's declaration): each car's x, y, v, theta and goal.

        `check_system` checks that the backup's step leaves a stable car's rows unchanged.
        """
        return state.agents, state.goals

    def step_checks(self, state: CarState, next_state: CarState) -> tuple[Array, Array]:
        """(safe_step, safe_step & stable(next_state)) for the shield's backup rollouts.

        `safe_step` implies `safe(next_state)` bit for bit (sampled: it is `safe(next_state)`;
        swept: its minimum includes the end distances computed as `safe` computes them), so
        the second array only needs the speeds; this halves a rollout step at N = 64.
        """
        ok = self.safe_step(state, next_state)
        return ok, ok & (next_state.speeds == 0)

    def recovery_check(
        self, state: CarState, first_actions: Array, horizon: int
    ) -> tuple[Callable[[Array], Array], Array] | None:
        """The shield's optional fast recoverability check (see `mamps.system`), or None.

        With a per-car backup ("brake", "planned") and the broad phase on,
        `mamps.cars.broad_phase.recovery_check`: both first actions' trajectories once per
        decision, then a lookup per configuration; None otherwise (the shield runs its
        generic rollout).
        """
        if not self.uses_broad_phase:
            return None
        return broad_phase.recovery_check(self, state, first_actions, horizon)

    @property
    def uses_broad_phase(self) -> bool:
        """Whether the shield's checks go through the braking broad phase."""
        if self.disturbance > 0:
            return False
        if self.broad_phase == "auto":
            return (
                self.backup_object.per_car and self.n_agents >= broad_phase.BROAD_PHASE_MIN_AGENTS
            )
        return self.broad_phase == "on"

    # ----------------------------------------------------------------------------- task

    @compiled_when_eager
    def reached(self, state: CarState) -> Array:
        """bool[N]: d(p_i, g_i) <= r_robot + r_goal."""
        return task.reached(self, state)

    def truncated(self, state: CarState) -> Array:
        """bool: the episode has run `episode_steps` steps."""
        return task.truncated(self, state)

    @compiled_when_eager
    def observe(self, state: CarState) -> Array:
        """(N, obs_dim) egocentric per-agent features (see `mamps.cars.task.observe`).

        observation="local": `mamps.cars.task.observe_local` (K nearest cars and obstacles).
        """
        if self.observation == "local":
            return task.observe_local(self, state)
        return task.observe(self, state)

    @compiled_when_eager
    def reward(self, state: CarState, actions: Array, next_state: CarState) -> Array:
        """(N,) per-agent reward at next_state: r_goal + lambda r_bonus + lambda' r_safe.

        Agent i's share: -d(p_i, g_i), plus lambda if d(p_i, g_i) <= epsilon, minus lambda'
        for each robot or obstacle it touches; summed over agents this is the paper's reward
        except that a robot-robot contact is counted once per robot.
        """
        del state, actions  # the paper's reward depends on the reached state only
        return task.reward(self, next_state)


def _validate(world: CarWorld) -> None:
    """A clear `ValueError` for the first invalid field of `world`'s configuration."""
    _check(
        isinstance(world.n_agents, int) and world.n_agents >= 1,
        "n_agents",
        world.n_agents,
        "an integer >= 1",
    )
    _check(
        isinstance(world.n_obstacles, int) and world.n_obstacles >= 0,
        "n_obstacles",
        world.n_obstacles,
        "an integer >= 0",
    )
    for name in (
        "arena_half_width",
        "dt",
        "wheelbase",
        "max_accel",
        "max_steer",
        "max_speed",
        "robot_radius",
    ):
        value = getattr(world, name)
        _check(math.isfinite(value) and value > 0, name, value, "a finite number > 0")
    _check(
        0 < world.swerve_decel_fraction <= 1,
        "swerve_decel_fraction",
        world.swerve_decel_fraction,
        "in (0, 1]",
    )
    for name in (
        "swerve_slow_speed",
        "plan_radius",
        "obstacle_radius",
        "goal_radius",
        "margin",
        "bonus_radius",
        "bonus_weight",
        "collision_weight",
    ):
        value = getattr(world, name)
        _check(math.isfinite(value) and value >= 0, name, value, "a finite number >= 0")
    _check(world.max_steer < math.pi / 2, "max_steer", world.max_steer, "below pi/2")
    _check(
        isinstance(world.episode_steps, int) and world.episode_steps >= 1,
        "episode_steps",
        world.episode_steps,
        "an integer >= 1",
    )
    _check(world.safety in ("swept", "sampled"), "safety", world.safety, '"swept" or "sampled"')
    _check(
        world.backup_policy in ("auto", *BACKUP_POLICIES),
        "backup_policy",
        world.backup_policy,
        " or ".join(f'"{b}"' for b in ("auto", *BACKUP_POLICIES)),
    )
    _check(
        world.broad_phase in ("auto", "on", "off"),
        "broad_phase",
        world.broad_phase,
        '"auto", "on" or "off"',
    )
    _check(
        world.broad_phase != "on" or world.backup_object.per_car,
        "broad_phase",
        world.broad_phase,
        '"auto" or "off" with this backup (the broad phase serves "brake" and "planned")',
    )
    _check(
        math.isfinite(world.disturbance) and world.disturbance >= 0,
        "disturbance",
        world.disturbance,
        "a finite number >= 0",
    )
    _check(
        world.disturbance == 0 or world.broad_phase != "on",
        "broad_phase",
        world.broad_phase,
        '"auto" or "off" when disturbance > 0 (the broad phase checks the nominal model)',
    )
    _check(
        world.pair_capacity is None
        or (isinstance(world.pair_capacity, int) and world.pair_capacity >= 1),
        "pair_capacity",
        world.pair_capacity,
        "None or an integer >= 1",
    )
    _check(
        world.observation_frame in ("body", "world"),
        "observation_frame",
        world.observation_frame,
        '"body" or "world"',
    )
    _check(
        world.observation in ("full", "local"),
        "observation",
        world.observation,
        '"full" or "local"',
    )
    _check(
        isinstance(world.observed_neighbours, int)
        and not isinstance(world.observed_neighbours, bool)
        and world.observed_neighbours >= 1,
        "observed_neighbours",
        world.observed_neighbours,
        "an integer >= 1 (slots for the nearest cars and obstacles)",
    )
    _check(
        isinstance(world.sensing_radius, int | float)
        and math.isfinite(world.sensing_radius)
        and world.sensing_radius > 0,
        "sensing_radius",
        world.sensing_radius,
        "a finite number > 0 (metres)",
    )
    max_clearance = max(world.agent_clearance, world.obstacle_clearance, 2 * world.obstacle_radius)
    side = 2 * (world.arena_half_width - max(world.robot_radius, world.obstacle_radius))
    covered = (world.n_agents + world.n_obstacles) * math.pi * max_clearance**2
    if side <= 0 or covered > PLACEMENT_DENSITY * side**2:
        need = math.sqrt(covered / PLACEMENT_DENSITY) / 2 + max(
            world.robot_radius, world.obstacle_radius
        )
        raise ValueError(
            f"arena_half_width={world.arena_half_width} is too small to place "
            f"{world.n_agents} agents, their goals and {world.n_obstacles} obstacles without "
            f"overlap; use arena_half_width >= {need:.3f}."
        )


def _place(world: CarWorld, key: Array) -> CarState:
    """A random stable start (`CarWorld.reset`): obstacles, agents, goals by rejection sampling."""
    n, m = world.n_agents, world.n_obstacles
    kinds = np.array([0] * m + [1] * n + [2] * n)  # 0 obstacle, 1 agent, 2 goal
    # need[a, b]: smallest centre distance between a new object of kind a and kind b.
    need = np.array(
        [
            [2 * world.obstacle_radius, world.obstacle_clearance, world.obstacle_clearance],
            [world.obstacle_clearance, world.agent_clearance, 0.0],
            [world.obstacle_clearance, 0.0, world.agent_clearance],
        ],
        np.float32,
    )
    need_sq = jnp.asarray(need[kinds][:, kinds] ** 2)  # (K, K)
    lim = world.arena_half_width - max(world.robot_radius, world.obstacle_radius)
    key_pos, key_head = jax.random.split(key)

    def place(placed: Array, k: Array) -> tuple[Array, None]:
        def candidate(i: Array) -> Array:
            return jax.random.uniform(
                jax.random.fold_in(jax.random.fold_in(key_pos, k), i), (2,), F32, -lim, lim
            )

        def clash(p: Array) -> Array:
            d_sq = jnp.sum((placed - p) ** 2, axis=-1)
            return jnp.any((jnp.arange(len(kinds)) < k) & (d_sq < need_sq[k]))

        def cond(c: tuple[Array, Array]) -> Array:
            return (c[0] < PLACEMENT_TRIES) & clash(c[1])

        def body(c: tuple[Array, Array]) -> tuple[Array, Array]:
            return c[0] + 1, candidate(c[0] + 1)

        _, p = jax.lax.while_loop(cond, body, (jnp.asarray(0), candidate(jnp.asarray(0))))
        return placed.at[k].set(p), None

    placed, _ = jax.lax.scan(place, jnp.zeros((len(kinds), 2), F32), jnp.arange(len(kinds)))
    headings = jax.random.uniform(key_head, (n,), F32, -jnp.pi, jnp.pi)
    agents = jnp.concatenate([placed[m : m + n], jnp.zeros((n, 1), F32), headings[:, None]], axis=1)
    return CarState(
        agents=agents,
        goals=placed[m + n :],
        obstacles=placed[:m],
        t=jnp.asarray(0, jnp.int32),
        invalid_action=jnp.zeros(n, bool),
        steer=world.initial_steer(),
    )


def _check(ok: bool, name: str, value: object, want: str) -> None:
    if not ok:
        raise ValueError(f"{name}={value!r} is invalid: it must be {want}.")
