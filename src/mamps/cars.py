"""The car world of the paper: N kinematic-bicycle robots, N goals, M circular obstacles.

`CarWorld` is a frozen configuration whose fields carry the paper's defaults; its methods are
pure JAX functions over a frozen `CarState`, so they can be jitted, vmapped and scanned.
It implements `mamps.MultiAgentSystem`, which is all the shield sees of it.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from typing import Any, Literal, ParamSpec, TypeVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from mamps.geometry import pairwise, segment_within, within
from mamps.records import record

F32 = jnp.float32
P = ParamSpec("P")
R = TypeVar("R")
BROAD_PHASE_MIN_AGENTS = 64
"""Agents from which `broad_phase="auto"` turns the braking broad phase on."""
PLACEMENT_TRIES = 256
"""Rejection-sampling tries per placed object in `reset` (each succeeds with p >= 1/2)."""
BackupName = Literal["brake", "swerve", "committed"]
BACKUP_POLICIES: tuple[str, ...] = ("brake", "swerve", "committed")
"""The car world's backup policies by name (see `CarWorld.backup_policy`)."""
SLIP_ROUNDING = 2.0**-20
"""Float32 rounding allowance per step and per metre of |x| + |y| in a disturbed world's
predicted slip (see `CarWorld._slip_bound`); about 4 ulps."""
_OMITTED: Any = object()  # CarState's slip, not given
PLACEMENT_DENSITY = 0.5
"""Largest fraction of the arena that the exclusion discs may cover (checked in the config)."""


@record
class CarState:
    """The state of a car world. Frozen; update with `eqx.tree_at` or `CarWorld` methods.

    `slip` is zero for a state that is known (a reset, a stepped real world); a disturbed
    world's prediction (`CarWorld.step` without a disturbance, what the shield simulates)
    grows it to the radius around each (x, y) within which the car's true position lies.
    """

    agents: Array  # (N, 4) float32: x, y, v, theta
    goals: Array  # (N, 2) float32: goal of agent i
    obstacles: Array  # (M, 2) float32: obstacle centres
    t: Array  # () int32: steps taken since reset
    invalid_action: Array  # (N,) bool: agent i sent a non-finite action on the last step
    slip: Array  # (N,) float32: bound on the distance of car i from (x, y) (0: known exactly)
    steer: Array | None  # (N,) float32: car i's steering on its last step where that step
    # executed the backup's action, else 0 (and after a reset); kept only by a world whose
    # backup reads it (backup_policy="committed"), else None

    def __init__(
        self,
        agents: Array,
        goals: Array,
        obstacles: Array,
        t: Array,
        invalid_action: Array,
        slip: Array = _OMITTED,
        steer: Array | None = None,
    ) -> None:
        """All fields by name; `slip` omitted is zeros (a known state), `steer` None.

        None: no steering memory (`CarWorld.reset` and `make_state` give a committed world's
        states zeros). Any other value is kept as given (JAX rebuilds states through here).
        """
        if slip is _OMITTED:
            slip = jnp.zeros(jnp.shape(agents)[:-1], F32)
        self.__dict__.update(  # frozen: set once, here
            agents=agents,
            goals=goals,
            obstacles=obstacles,
            t=t,
            invalid_action=invalid_action,
            slip=slip,
            steer=steer,
        )

    @property
    def positions(self) -> Array:
        """(..., N, 2) agent positions (works on batched states too)."""
        return self.agents[..., :2]

    @property
    def speeds(self) -> Array:
        """(..., N) agent speeds."""
        return self.agents[..., 2]

    @property
    def headings(self) -> Array:
        """(..., N) agent headings in radians."""
        return self.agents[..., 3]


EAGER_PROGRAMS = 256
"""Compiled programs kept by the car world's eager calls (see `_compiled_when_eager`)."""


def _compiled_when_eager(method: Callable[P, R]) -> Callable[P, R]:
    """`method` as one compiled program when called outside a trace; itself inside one.

    Called op by op, a world method dispatches dozens of tiny XLA operations (a README loop
    iteration with eager `observe`, `step` and `safe` takes about 25 ms; jitted, about 0.4 ms).
    Inside `jit`, `vmap`, `grad` or `scan` its arguments are tracers and it runs as written,
    so traced programs are unchanged. Eagerly the program is compiled once per world
    configuration, method and argument shapes (the world is hashable and its methods
    depend on its fields alone), and kept in a cache of EAGER_PROGRAMS entries. Either way
    each `CarState` argument is checked against the world (`_check_state`) when the method
    is traced, so an eager call whose program is cached pays nothing for it.
    """

    @functools.wraps(method)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        if any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves((args, kwargs))):
            return _checked(method, *args, **kwargs)
        world, *rest = args
        program: Callable[..., R] = _eager_program(world, method)
        return program(*rest, **kwargs)

    return wrapper


def _checked(method: Callable[..., R], *args: Any, **kwargs: Any) -> R:
    """`method(world, ...)` after `_check_state` of each `CarState` argument."""
    world, *rest = args
    for value in (*rest, *kwargs.values()):
        if isinstance(value, CarState):
            _check_state(world, value)
    return method(*args, **kwargs)


def _check_state(world: CarWorld, state: CarState) -> None:
    """A clear error for a state of another world.

    Only each array's last axes are checked, so a batch of states still passes where the
    method broadcasts over it (`reached`, for one).
    """
    n, m = world.n_agents, world.n_obstacles
    want = {"agents": (n, 4), "goals": (n, 2), "obstacles": (m, 2), "invalid_action": (n,)}
    want |= {"slip": (n,)} | ({} if state.steer is None else {"steer": (n,)})
    for name, tail in want.items():
        shape = jnp.shape(getattr(state, name))
        if shape[len(shape) - len(tail) :] != tail:
            raise ValueError(
                f"state.{name} has shape {shape}; this world (n_agents={n}, n_obstacles={m}) "
                f"needs {tail}: is it a state of another world?"
            )


@functools.lru_cache(maxsize=EAGER_PROGRAMS)
def _eager_program(world: object, method: Callable[..., R]) -> Callable[..., R]:
    @functools.wraps(method)  # the program keeps the method's name (compile logs, profiles)
    def program(*args: Any, **kwargs: Any) -> R:
        return _checked(method, world, *args, **kwargs)

    return jax.jit(program)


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
    backup_policy: BackupName = "swerve"
    """The shield's backup (`backup`): "brake" is the paper's (full braking, straight);
    "swerve" steers fully away from the nearest robot or obstacle ahead while it brakes, so
    a car stops turned away from what it was about to hit instead of facing it (a car that
    cannot reverse and stops facing an obstacle can never move again). "committed" is the
    swerve, except that a car whose last step executed the backup's action at full lock
    keeps that steering until it stops (the state's `steer` remembers it; a policy's own
    full lock does not commit): its steering then no longer depends on the positions, so a
    shield assuming a slip bound (`disturbance` > 0) can trust its rollouts where the
    swerve's would be uncertain (docs/robust.md). All stop within `recovery_horizon` and
    keep a car at rest at rest. The default is "swerve" (its liveness against the brake:
    docs/backups.md); "brake" is the paper's."""
    swerve_slow_speed: float = 1.0
    """At or below this speed the swerve, while it steers, brakes at only
    `swerve_decel_fraction` of max_accel, so that a slow car turns further before it stops."""
    swerve_decel_fraction: float = 0.25
    """Fraction of max_accel the swerve brakes with while steering at or below
    `swerve_slow_speed` (1.0: always full braking)."""
    broad_phase: Literal["auto", "on", "off"] = "auto"
    """The shield's exact broad phase for the "brake" backup (`mamps.braking`): "on", "off"
    (the dense test of every pair at every rollout step), or "auto": on from
    BROAD_PHASE_MIN_AGENTS agents. The decisions are the same either way; "on" needs
    backup_policy="brake" (the swerve's rollouts depend on the other cars)."""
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
        _check(
            isinstance(self.n_agents, int) and self.n_agents >= 1,
            "n_agents",
            self.n_agents,
            "an integer >= 1",
        )
        _check(
            isinstance(self.n_obstacles, int) and self.n_obstacles >= 0,
            "n_obstacles",
            self.n_obstacles,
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
            value = getattr(self, name)
            _check(math.isfinite(value) and value > 0, name, value, "a finite number > 0")
        _check(
            0 < self.swerve_decel_fraction <= 1,
            "swerve_decel_fraction",
            self.swerve_decel_fraction,
            "in (0, 1]",
        )
        for name in (
            "swerve_slow_speed",
            "obstacle_radius",
            "goal_radius",
            "margin",
            "bonus_radius",
            "bonus_weight",
            "collision_weight",
        ):
            value = getattr(self, name)
            _check(math.isfinite(value) and value >= 0, name, value, "a finite number >= 0")
        _check(self.max_steer < math.pi / 2, "max_steer", self.max_steer, "below pi/2")
        _check(
            isinstance(self.episode_steps, int) and self.episode_steps >= 1,
            "episode_steps",
            self.episode_steps,
            "an integer >= 1",
        )
        _check(self.safety in ("swept", "sampled"), "safety", self.safety, '"swept" or "sampled"')
        _check(
            self.backup_policy in BACKUP_POLICIES,
            "backup_policy",
            self.backup_policy,
            " or ".join(f'"{b}"' for b in BACKUP_POLICIES),
        )
        _check(
            self.broad_phase in ("auto", "on", "off"),
            "broad_phase",
            self.broad_phase,
            '"auto", "on" or "off"',
        )
        _check(
            self.broad_phase != "on" or self.backup_policy == "brake",
            "broad_phase",
            self.broad_phase,
            '"auto" or "off" with backup_policy="swerve" (the broad phase serves "brake")',
        )
        _check(
            math.isfinite(self.disturbance) and self.disturbance >= 0,
            "disturbance",
            self.disturbance,
            "a finite number >= 0",
        )
        _check(
            self.disturbance == 0 or self.broad_phase != "on",
            "broad_phase",
            self.broad_phase,
            '"auto" or "off" when disturbance > 0 (the broad phase checks the nominal model)',
        )
        _check(
            self.pair_capacity is None
            or (isinstance(self.pair_capacity, int) and self.pair_capacity >= 1),
            "pair_capacity",
            self.pair_capacity,
            "None or an integer >= 1",
        )
        _check(
            self.observation_frame in ("body", "world"),
            "observation_frame",
            self.observation_frame,
            '"body" or "world"',
        )
        side = 2 * (self.arena_half_width - max(self.robot_radius, self.obstacle_radius))
        covered = (self.n_agents + self.n_obstacles) * math.pi * self._max_clearance**2
        if side <= 0 or covered > PLACEMENT_DENSITY * side**2:
            need = math.sqrt(covered / PLACEMENT_DENSITY) / 2 + max(
                self.robot_radius, self.obstacle_radius
            )
            raise ValueError(
                f"arena_half_width={self.arena_half_width} is too small to place "
                f"{self.n_agents} agents, their goals and {self.n_obstacles} obstacles without "
                f"overlap; use arena_half_width >= {need:.3f}."
            )

    # ----------------------------------------------------------------------------- sizes

    @property
    def action_dim(self) -> int:
        """Per-agent action size: [acceleration, steering]."""
        return 2

    @property
    def obs_dim(self) -> int:
        """Per-agent observation size (see `observe`)."""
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
    def _max_clearance(self) -> float:
        return max(self.agent_clearance, self.obstacle_clearance, 2 * self.obstacle_radius)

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
        v, steps = np.float32(self.max_speed), 0
        dt = np.float32(self.dt)
        full = np.float32(-self.max_accel) * dt
        gentle = np.float32(-self.max_accel * self.swerve_decel_fraction) * dt
        slow = self.backup_policy != "brake" and self.swerve_decel_fraction < 1
        while v > 0:
            dv = gentle if slow and v <= np.float32(self.swerve_slow_speed) else full
            v = np.clip(v + dv, np.float32(0), np.float32(self.max_speed))
            steps += 1
        return steps + 1 + int(slow)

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
        (backup_policy="committed"), else None.
        """
        if self.backup_policy != "committed":
            return None
        return jnp.zeros((*shape, self.n_agents), F32)

    @_compiled_when_eager
    def reset(self, key: Array) -> CarState:
        """A random stable start: everyone at rest, nothing overlapping, goals clear of obstacles.

        Obstacles, then agents, then goals are placed uniformly by rejection sampling against
        what is already placed. Deterministic per key; jit- and vmap-able.
        """
        n, m = self.n_agents, self.n_obstacles
        kinds = np.array([0] * m + [1] * n + [2] * n)  # 0 obstacle, 1 agent, 2 goal
        # need[a, b]: smallest centre distance between a new object of kind a and kind b.
        need = np.array(
            [
                [2 * self.obstacle_radius, self.obstacle_clearance, self.obstacle_clearance],
                [self.obstacle_clearance, self.agent_clearance, 0.0],
                [self.obstacle_clearance, 0.0, self.agent_clearance],
            ],
            np.float32,
        )
        need_sq = jnp.asarray(need[kinds][:, kinds] ** 2)  # (K, K)
        lim = self.arena_half_width - max(self.robot_radius, self.obstacle_radius)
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
        agents = jnp.concatenate(
            [placed[m : m + n], jnp.zeros((n, 1), F32), headings[:, None]], axis=1
        )
        return CarState(
            agents=agents,
            goals=placed[m + n :],
            obstacles=placed[:m],
            t=jnp.asarray(0, jnp.int32),
            invalid_action=jnp.zeros(n, bool),
            steer=self.initial_steer(),
        )

    # ----------------------------------------------------------------------------- dynamics

    @_compiled_when_eager
    def step(self, state: CarState, actions: Array, disturbance: Array | None = None) -> CarState:
        """One Euler step of the kinematic bicycle; actions (N, 2) are [accel, steer].

        A non-finite action is replaced by the backup action (brake, straight) for that agent,
        and `invalid_action` of the returned state says which agents sent one. A committed
        world's step records in `steer` each car's steering where the (clipped) action it
        executed is exactly `backup(state)`'s, and 0 where it is not: only the backup
        commits, not a policy that steers at full lock.

        `disturbance` (N, 2), the slip w_i of each car, is added to the positions after the
        Euler update, each scaled down to the bound D v_i dt where it is longer (a non-finite
        one counts as 0): the real, disturbed world. Without it the step is the model: the
        nominal positions, and with D > 0 each `slip` grows by the bound (the set of positions
        the car may be in), which is what the shield simulates.
        """
        # 1) sanitise and clip the actions
        actions = jnp.asarray(actions, F32)
        if actions.shape != (self.n_agents, self.action_dim):
            raise ValueError(
                f"actions has shape {actions.shape}; this world needs "
                f"{(self.n_agents, self.action_dim)} (one [accel, steer] per agent)."
            )
        invalid = ~jnp.all(jnp.isfinite(actions), axis=-1)
        actions = jnp.where(invalid[:, None], self._brake(), actions)
        accel = jnp.clip(actions[:, 0], -self.max_accel, self.max_accel)
        steer = jnp.clip(actions[:, 1], -self.max_steer, self.max_steer)
        memory = state.steer
        if self.backup_policy == "committed":  # the backup's steering, where it was executed
            backup = jax.lax.stop_gradient(self.backup(state))
            on_backup = (accel == backup[:, 0]) & (steer == backup[:, 1])
            memory = jnp.where(on_backup, steer, F32(0))
        # 2) integrate (explicit Euler, float32)
        agents = self._integrate(state.agents, accel, steer)
        # 3) the disturbance: a given slip moves the positions; none grows the predicted set
        slip = state.slip
        if disturbance is not None:
            agents = agents.at[:, :2].add(self._bounded(state, disturbance))
        elif self.disturbance > 0:
            slip = slip + self._slip_bound(state)
        return CarState(
            agents=agents,
            goals=state.goals,
            obstacles=state.obstacles,
            t=state.t + 1,
            invalid_action=invalid,
            slip=slip,
            steer=memory,
        )

    def _slip_bound(self, state: CarState) -> Array:
        """(N,) how far a step from `state` may move each car off its Euler position.

        D v dt, plus a float32 rounding allowance of SLIP_ROUNDING (1 + |x| + |y|) for a
        moving car: two predictions from positions a slip apart round differently by a few
        ulps per step, and the allowance keeps the prediction from the next real state inside
        the one made from this state (the robust Theorem 1's induction; docs/robust.md).
        """
        p, v = state.positions, state.speeds
        scale = F32(1) + jnp.abs(p[:, 0]) + jnp.abs(p[:, 1])
        moving = v > 0
        return jnp.where(
            moving, F32(self.disturbance * self.dt) * v + F32(SLIP_ROUNDING) * scale, F32(0)
        )

    def _bounded(self, state: CarState, disturbance: Array) -> Array:
        """The slips (N, 2), each scaled to length <= D v dt (non-finite ones: 0)."""
        w = jnp.asarray(disturbance, F32)
        if w.shape != (self.n_agents, 2):
            raise ValueError(
                f"disturbance has shape {w.shape}; this world needs {(self.n_agents, 2)}."
            )
        w = jnp.where(jnp.all(jnp.isfinite(w), axis=-1, keepdims=True), w, F32(0))
        bound = F32(self.disturbance * self.dt) * state.speeds
        length = jnp.sqrt(jnp.sum(w * w, axis=-1))
        shrink = jnp.where(length > bound, bound / jnp.maximum(length, F32(1e-30)), F32(1))
        return w * shrink[:, None]

    def _euler(self, agents: Array, accel: Array, steer: Array, sincos: _SinCos) -> Array:
        """The Euler step's formula over any leading axes, with `sincos` for the heading."""
        x, y, v, theta = (agents[..., i] for i in range(4))
        dt = F32(self.dt)
        sin, cos = sincos(theta)
        return jnp.stack(
            [
                x + v * cos * dt,
                y + v * sin * dt,
                jnp.clip(v + accel * dt, F32(0), F32(self.max_speed)),
                theta + (v / F32(self.wheelbase)) * self._tan_steer(steer) * dt,
            ],
            axis=-1,
        )

    def _integrate(
        self, agents: Array, accel: Array, steer: Array, sincos: _SinCos | None = None
    ) -> Array:
        """`_euler` with the heading's sin and cos by `_sincos`, dispatched for speed.

        The values are always those of `_sincos`, elementwise: Cephes' polynomials while
        |theta| <= SINCOS_LIMIT, XLA's sin and cos beyond. Unbatched and in small batches both
        are computed and selected, unless `sincos` is `_sincos_branching` (the shield's
        rollouts: one `lax.cond` skips XLA's when every heading is in range); under a `vmap` of
        COND_MIN_AGENTS agents or more one `lax.cond` over the whole batch skips XLA's sin and
        cos when every heading is in range (always, in practice: a car turning as hard as it
        can takes over 10,000 steps to wind up 8192 rad), and XLA fuses the step into one
        polynomial kernel, which makes a batch-1024 step about 2.3x faster than computing
        both and selecting (benchmarks/world_step.py). Autodiff sees the plain formula with
        jnp.sin and jnp.cos.
        """
        sincos = _sincos if sincos is None else sincos

        @jax.custom_batching.custom_vmap
        def dispatch(a: Array, u: Array, d: Array) -> Array:
            return self._euler(a, u, d, sincos)

        @dispatch.def_vmap
        def batched(
            size: int, in_batched: list[bool], a: Array, u: Array, d: Array
        ) -> tuple[Array, bool]:
            a, u, d = (
                x if b else jnp.broadcast_to(x, (size, *x.shape))
                for x, b in zip((a, u, d), in_batched, strict=True)
            )
            if u.size < COND_MIN_AGENTS:
                return dispatch(a, u, d), True
            in_range = jnp.all(jnp.abs(a[..., 3]) <= SINCOS_LIMIT)
            fast = functools.partial(self._euler, sincos=_sincos_poly)
            return jax.lax.cond(in_range, fast, dispatch, a, u, d), True

        @jax.custom_jvp
        def integrate(a: Array, u: Array, d: Array) -> Array:
            return dispatch(a, u, d)

        @integrate.defjvp
        def integrate_jvp(
            primals: tuple[Array, Array, Array], tangents: tuple[Array, Array, Array]
        ) -> tuple[Array, Array]:
            plain = functools.partial(self._euler, sincos=_sincos_xla)
            return integrate(*primals), jax.jvp(plain, primals, tangents)[1]

        return integrate(agents, accel, steer)

    def _tan_steer(self, steer: Array) -> Array:
        """The tangent of a clipped steering angle, to float32 accuracy.

        XLA's CPU `tan` is a slow scalar path (about 7x `sin`, measured with jax 0.10.2), and
        would be most of the cost of a batched step. With max_steer <= pi/4 (the default) the
        argument never needs range reduction, so Cephes' single-precision polynomial
        (`_tan_quarter_pi`) gives the same values to about 1 ulp; wider steering falls back
        to `jnp.tan`.
        """
        if self.max_steer <= math.pi / 4:
            return _tan_quarter_pi(steer)
        return jnp.tan(steer)

    def _brake(self) -> Array:
        return jnp.asarray([-self.max_accel, 0.0], F32)

    @_compiled_when_eager
    def backup(self, state: CarState) -> Array:
        """The backup policy's actions (N, 2), a function of the state alone.

        "brake" (the paper's): full braking, zero steering. "swerve": the steering at its
        limit away from the nearest robot or obstacle centre ahead of the car (forward
        component > 0 in its own frame; turning left when it lies dead ahead), straight when
        nothing is ahead; full braking, except that a car at or below `swerve_slow_speed`
        that steers brakes at `swerve_decel_fraction` of it, turning further before it
        stops. "committed": the swerve, but a car whose last step executed this backup's
        action at full lock (`state.steer` = +-max_steer) steers so again. The
        speed falls every step either way, and a car at rest neither moves nor turns, so
        stable agents stay stable.
        """
        brake = jnp.broadcast_to(self._brake(), (self.n_agents, 2))
        if self.backup_policy == "brake":
            return brake
        steer = self._swerve_steer(state)
        if self.backup_policy == "committed":
            steer = jnp.where(self._committed(state), self._memory(state), steer)
        gentle = (steer != 0) & (state.speeds <= F32(self.swerve_slow_speed))
        decel = F32(self.max_accel * self.swerve_decel_fraction)
        accel = jnp.where(gentle, -decel, -F32(self.max_accel))
        return jnp.stack([accel, steer], axis=-1)

    def _swerve_steer(self, state: CarState) -> Array:
        """(N,) steering away from the nearest object ahead: -max_steer, 0 or +max_steer.

        The nearest is the first index at the smallest distance (argmin's choice). With up
        to 16 neighbours (N + M) one variadic reduction finds it, the side it lies on and
        whether anything is ahead (one kernel for five: a swerve rollout step at N = 4 takes
        0.48 us against 0.61 us with separate reductions); with more, plain min-reductions,
        as XLA's CPU variadic reduction is a slow scalar path on long rows (argmin costs 23x
        a braking rollout step at N = 64). Both give the same steering bit for bit.
        """
        mask, dx, dy, ahead, left = self._in_car_frames(state)
        candidate = mask & (ahead > 0)
        dist_sq = jnp.where(candidate, dx * dx + dy * dy, jnp.inf)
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
        away = jnp.where(on_left, -F32(self.max_steer), F32(self.max_steer))
        return jnp.where(any_ahead, away, F32(0))

    def _in_car_frames(self, state: CarState) -> tuple[np.ndarray, Array, Array, Array, Array]:
        """(mask, dx, dy, ahead, left), each (N, N + M): every other object j seen from car i.

        dx, dy: j's centre relative to car i's (exactly j - i) in the world frame; ahead and
        left: the same in car i's own frame (forward, leftward); mask: j is another car or an
        obstacle. The geometry of the swerve's steering and of `_swerve_determined`. The
        heading's sin and cos by `_sincos_branching` (`_sincos`'s values).
        """
        _, mask = self._clearances()
        p, th = state.positions, state.headings
        qx, qy = pairwise(p, jnp.concatenate([p, state.obstacles]))  # (N, N + M): i - j
        dx, dy = -qx, -qy
        sin, cos = (a[:, None] for a in _sincos_branching(th))
        return mask, dx, dy, cos * dx + sin * dy, -sin * dx + cos * dy

    def backup_step(self, state: CarState) -> CarState:
        """`step(state, backup(state))` for the shield's rollouts, the same state bit for bit.

        The backup's actions are finite and within the action limits, so `step`'s sanitising
        and clipping leave them as they are; this skips them (two of the dozen kernels of a
        rollout step at N = 4). With a disturbance it is `step` itself. The Euler step takes
        its sin and cos from `_sincos_branching`, as the swerve's steering does, which leaves
        out XLA's (same values; XLA's take 12 us of a 70 us batch-1 decision in the README
        loop).
        """
        actions = self.backup(state)
        if self.disturbance > 0:
            return self.step(state, actions)
        agents = self._integrate(
            state.agents, actions[:, 0], actions[:, 1], sincos=_sincos_branching
        )
        valid = jnp.zeros(self.n_agents, bool)
        state = eqx.tree_at(
            lambda s: (s.agents, s.t, s.invalid_action), state, (agents, state.t + 1, valid)
        )
        if self.backup_policy == "committed":
            state = eqx.tree_at(lambda s: s.steer, state, actions[:, 1])
        return state

    def _memory(self, state: CarState) -> Array:
        """`state.steer`, which a committed world's backup needs (a clear error if absent)."""
        if state.steer is None:
            raise ValueError(
                'backup_policy="committed" reads each car\'s last steering from '
                "CarState.steer, and this state has none: make states with this world's "
                "reset or make_state, or pass steer= (zeros for a start) to CarState."
            )
        return jnp.asarray(state.steer, F32)

    def _committed(self, state: CarState) -> Array:
        """bool[N]: car i's memory holds a full lock, which the committed backup holds.

        That is, its last step executed the backup's action, steering at full lock.
        """
        return jnp.abs(self._memory(state)) == F32(self.max_steer)

    def recovers_within(self, state: CarState, steps: Array) -> Array:
        """bool[N]: the backup is sure to stop car i safely within `steps` steps from `state`.

        The shield's optional early decision (`mamps.system`), for the exact world only
        (disturbance > 0: all False). Whatever the backup steers, a car's remaining path
        is at most `_stopping_bounds`' reach, so every later position of car i lies in the
        disc of that radius around its position. Car i is sure when its disc is farther than
        the clearance from every other car's disc and from every obstacle, by an allowance of
        1 mm per metre of the coordinates and reaches involved (float32 rounding over a
        rollout is below 0.1 mm per metre), and its stop takes at most `steps` steps: then
        no later step of car i can be unsafe (every point of a step between two points of
        the discs is in them, swept or sampled), and it comes to rest in time.
        """
        if self.disturbance > 0:
            return jnp.zeros(self.n_agents, bool)
        reach, stop_steps = self._stopping_bounds(state.speeds)
        finite = jnp.isfinite(state.headings) & (stop_steps <= steps)
        return self._discs_clear(state, reach) & finite

    def _discs_clear(self, state: CarState, radius: Array) -> Array:
        """bool[N]: car i's disc of `radius`_i is clear of every other car's disc and obstacle.

        Clear: farther apart than the clearance, by 1 mm per metre of |x| + |y| + radius of
        both (float32 rounding over a rollout is below 0.1 mm per metre); a non-finite gap
        (an infinite or NaN radius or position) is never clear. The rule of both
        `recovers_within` and `_clear_whatever_it_steers`.
        """
        _, mask = self._clearances()
        n, m = self.n_agents, self.n_obstacles
        p = state.positions
        objects = jnp.concatenate([p, state.obstacles])
        radii = jnp.concatenate([radius, jnp.zeros(m, F32)])
        size = jnp.sum(jnp.abs(objects), axis=1) + radii  # (N + M,): |x| + |y| + radius
        qx, qy = pairwise(p, objects)
        slack = F32(1e-3) * (1 + size[:n, None] + size[None])
        gap = radius[:, None] + radii[None] + self._clear_lengths()[None] + slack
        apart = (qx * qx + qy * qy >= gap * gap) & jnp.isfinite(gap)  # inf, NaN: not sure
        return jnp.all(apart | ~mask, axis=1)

    def _stopping_bounds(self, speeds: Array) -> tuple[Array, Array]:
        """Upper bounds (N,) on the path length and on the steps to rest under the backup.

        The slowest profile, which every backup step matches or beats: the speed falls by
        d = max_accel dt above s = `swerve_slow_speed` and by f d at or below it (f =
        `swerve_decel_fraction`; the brake: s = 0). Its Euler path from speed v (each step
        moves v dt, the speed at its start) sums to at most (max(v, s)^2 - s^2) / (2 a) +
        min(v, s)^2 / (2 f a) + (v + 2 d) dt / 2, in at most (max(v, s) - s) / d +
        min(v, s) / (f d) + 1 steps; a few steps are added for float32 rounding.
        """
        v = jnp.abs(speeds)
        a, dt = F32(self.max_accel), F32(self.dt)
        d = a * dt
        if self.backup_policy != "brake":
            s, f = F32(self.swerve_slow_speed), F32(self.swerve_decel_fraction)
        else:
            s, f = F32(0), F32(1)
        hi, lo = jnp.maximum(v, s), jnp.minimum(v, s)
        reach = (hi * hi - s * s) / (2 * a) + lo * lo / (2 * f * a) + (v + 2 * d) * dt / 2
        stop_steps = ((hi - s) / d + lo / (f * d)) * F32(1.001) + 3
        return reach, stop_steps

    # ----------------------------------------------------------------------------- safety

    def _clearances(self) -> tuple[np.ndarray, np.ndarray]:
        """Squared clearances (N + M,) to [agents..., obstacles...] and the (N, N + M) mask.

        The mask leaves out each agent itself. Agents and obstacles are tested as one
        (N, N + M) matrix of neighbours. Besides being one kernel instead of two, this avoids
        a slow path of XLA's CPU backend: the self-pairwise (N, N) kernel `p_i - p_j` of one
        array against itself runs 3-5x slower than the same work against the concatenated
        neighbours (measured at N = 64 with jax 0.10.2: 20-35 us against 6.8 us per swept
        check, obstacles included).
        """
        n, m = self.n_agents, self.n_obstacles
        clear = self._clear_lengths()
        mask = np.concatenate([~np.eye(n, dtype=bool), np.ones((n, m), bool)], axis=1)
        return clear * clear, mask

    def _clear_lengths(self) -> np.ndarray:
        """Clearances (N + M,) float32 to [agents..., obstacles...] (unsquared)."""
        return np.concatenate(
            [
                np.full(self.n_agents, self.agent_clearance, np.float32),
                np.full(self.n_obstacles, self.obstacle_clearance, np.float32),
            ]
        )

    def _thresholds(self, slip: Array) -> Array | np.ndarray:
        """Squared contact distances (N + M,), or (N, N + M) inflated by the slips.

        With disturbance 0 the clearances alone (`slip` is ignored). Else pair (i, j) is
        tested against (c_ij + slip_i + slip_j)^2 and (i, obstacle k) against
        (c_ik + slip_i)^2: the true positions lie within the slips of the nominal ones.
        """
        if self.disturbance == 0:
            return self._clearances()[0]
        clear = self._clear_lengths()  # squared: `clear_sq`, so zero slips test the same
        others = jnp.concatenate([slip, jnp.zeros(self.n_obstacles, F32)])
        reach = clear[None] + slip[:, None] + others[None]
        return reach * reach

    def _contacts(self, state: CarState, robust: bool = True) -> Array:
        """(N, N + M) bool: agent i is closer than the clearance to agent j / obstacle k.

        `robust`: the clearance inflated by the slips (see `_thresholds`); else the bare one.
        """
        clear_sq, mask = self._clearances()
        limit = self._thresholds(state.slip) if robust else clear_sq
        p = state.positions
        dx, dy = pairwise(p, jnp.concatenate([p, state.obstacles]))
        return within(dx, dy, limit) & mask

    @_compiled_when_eager
    def safe(self, state: CarState) -> Array:
        """bool[N]: agent i is clear of every robot and obstacle at this state (X_safe^i).

        Clear means d(p_i, p_j) >= 2 r_robot + m and d(p_i, z_k) >= r_robot + r_obs + m,
        for every position within the slips (disturbance > 0): each distance exceeds the
        clearance by slip_i + slip_j (slip_i for an obstacle).
        """
        return ~jnp.any(self._contacts(state), axis=1)

    @_compiled_when_eager
    def safe_step(self, state: CarState, next_state: CarState) -> Array:
        """bool[N]: agent i is safe on the transition from state to next_state.

        Sampled: safe at next_state. Swept: safe at every instant of the straight,
        constant-velocity Euler segments between the two states (closed-form closest approach).
        With slips, each segment's clearance is inflated by the larger slip of its two ends:
        a point of the segment between two true positions lies within that of the nominal
        segment's point.
        """
        if self.safety == "sampled":
            ok = self.safe(next_state)
        else:
            _, mask = self._clearances()
            limit = self._thresholds(jnp.maximum(state.slip, next_state.slip))
            p0, p1, z = state.positions, next_state.positions, state.obstacles
            rel0 = pairwise(p0, jnp.concatenate([p0, z]))
            rel1 = pairwise(p1, jnp.concatenate([p1, z]))
            ok = ~jnp.any(segment_within(*rel0, *rel1, limit) & mask, axis=1)
        if self.disturbance > 0 and self.backup_policy != "brake":
            sure = self._swerve_determined(state) | self._clear_whatever_it_steers(state)
            if self.backup_policy == "committed":
                sure = sure | self._committed(state)  # its steering is the memory's
            ok = ok & (sure | (state.speeds == 0))
        return ok

    def _clear_whatever_it_steers(self, state: CarState) -> Array:
        """bool[N]: car i cannot touch anything before it stops, however any car steers.

        Every later true position of car j lies in the disc around its (x, y) of radius
        slip_j + (1 + D) R_j, R_j the `_stopping_bounds` reach of its speed (its remaining path
        under the backup, whatever the steering; the slips on that path add at most D R_j).
        Car i is clear when its disc is farther than the clearance from every other car's disc
        and every obstacle, by 1 mm per metre of the coordinates and radii involved (float32
        rounding). The discs of a later state lie within these, so the rule holds on from
        here: where it holds, the swerve's steering need not be determined.
        """
        reach, _ = self._stopping_bounds(state.speeds)
        return self._discs_clear(state, reach * F32(1 + self.disturbance) + state.slip)

    def _swerve_determined(self, state: CarState) -> Array:
        """bool[N]: the swerve steers car i alike for every position within the slips.

        The swerve's steering is a function of the positions, which slip moves: only where it
        cannot change is a disturbed backup rollout the nominal one shifted by the slips (the
        same speeds and headings), so that the slip-inflated checks bound it. Sufficient
        conditions, by 1-Lipschitz margins with e_ij = slip_i + slip_j (slip_i for an
        obstacle), on the objects that may be ahead (`ahead_ij + e_ij > 0`): there are none
        (it goes straight), or some object is surely ahead (`ahead_ij > e_ij`) and every
        object that may be the nearest one ahead (may be ahead, and `d_ij - e_ij <= u_i`, u_i
        the least `d_ik + e_ik` over the objects surely ahead, a bound on the true nearest
        distance) lies surely on one and the same side (`left_ij > e_ij` for all of them, or
        `-left_ij > e_ij` for all): whichever of them is the nearest, the swerve turns away
        from that side, in the nominal state as in every true one. Each margin only grows
        as the slips shrink within their discs, so a state of a later rollout, which lies
        within the tube of an earlier one, passes where the earlier one did. Where the
        conditions fail, `safe_step` counts the car unsafe (conservative).
        """
        mask, dx, dy, ahead, left = self._in_car_frames(state)
        r = state.slip
        slips = r[:, None] + jnp.concatenate([r, jnp.zeros(self.n_obstacles, F32)])[None]
        # plus a rounding allowance: the steering's own program may round ahead and left
        # differently by an ulp or so, which decides where a margin is zero (a car at rest,
        # an obstacle); scaled with the slips too, so that the margins stay monotone
        e = slips * F32(1 + 1e-5) + F32(1e-6) * (1 + jnp.abs(dx) + jnp.abs(dy))
        dist = jnp.sqrt(dx * dx + dy * dy)
        possible = mask & (ahead + e > 0)
        sure = mask & (ahead > e)
        bound = jnp.min(jnp.where(sure, dist + e, jnp.inf), axis=1, keepdims=True)
        nearest = possible & (dist - e <= bound)  # may be the nearest object ahead
        one_side = jnp.all(~nearest | (left > e), axis=1) | jnp.all(~nearest | (-left > e), axis=1)
        return jnp.where(jnp.any(possible, axis=1), jnp.any(sure, axis=1) & one_side, True)

    @_compiled_when_eager
    def stable(self, state: CarState) -> Array:
        """bool[N]: agent i is at rest and safe (X_stable^i)."""
        return (state.speeds == 0) & self.safe(state)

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

        With the "brake" backup and the broad phase on, `mamps.braking.recovery_check`:
        both first actions' trajectories once per decision, then a lookup per configuration;
        None otherwise (the shield runs its generic rollout).
        """
        if not self.uses_broad_phase:
            return None
        from mamps import braking

        return braking.recovery_check(self, state, first_actions, horizon)

    @property
    def uses_broad_phase(self) -> bool:
        """Whether the shield's checks go through the braking broad phase."""
        if self.disturbance > 0:
            return False
        if self.broad_phase == "auto":
            return self.backup_policy == "brake" and self.n_agents >= BROAD_PHASE_MIN_AGENTS
        return self.broad_phase == "on"

    @_compiled_when_eager
    def reached(self, state: CarState) -> Array:
        """bool[N]: d(p_i, g_i) <= r_robot + r_goal."""
        d_sq = jnp.sum((state.positions - state.goals) ** 2, axis=-1)
        return d_sq <= F32(self.robot_radius + self.goal_radius) ** 2

    def truncated(self, state: CarState) -> Array:
        """bool: the episode has run `episode_steps` steps."""
        return state.t >= self.episode_steps

    # ----------------------------------------------------------------------------- learning

    @_compiled_when_eager
    def observe(self, state: CarState) -> Array:
        """(N, obs_dim) egocentric per-agent features (MPE's, relative to the agent).

        Agent i sees [v_i, cos th_i, sin th_i, x_i, y_i] and then, in the frame named by
        `observation_frame` ("body": x ahead, y to the left; "world": MPE's axes):
        g_i - p_i; for every other agent j in index order p_j - p_i and vel_j - vel_i;
        z_k - p_i for every obstacle.
        """
        p, v, th = state.positions, state.speeds, state.headings
        cos, sin = jnp.cos(th), jnp.sin(th)
        vel = v[:, None] * jnp.stack([cos, sin], axis=-1)
        n = self.n_agents
        others = np.array([[j for j in range(n) if j != i] for i in range(n)], np.int32)
        others = others.reshape(n, n - 1)

        def body_frame(vec: Array) -> Array:  # (N, K, 2) world-frame vectors of agent i
            if self.observation_frame == "world":
                return vec
            fwd = cos[:, None] * vec[..., 0] + sin[:, None] * vec[..., 1]
            left = -sin[:, None] * vec[..., 0] + cos[:, None] * vec[..., 1]
            return jnp.stack([fwd, left], axis=-1)

        goal = body_frame((state.goals - p)[:, None])  # (N, 1, 2)
        rel_p = body_frame(p[others] - p[:, None])  # (N, N-1, 2)
        rel_v = body_frame(vel[others] - vel[:, None])
        rel_z = body_frame(state.obstacles[None] - p[:, None])  # (N, M, 2)
        return jnp.concatenate(
            [
                v[:, None],
                cos[:, None],
                sin[:, None],
                p,
                goal.reshape(n, 2),
                jnp.concatenate([rel_p, rel_v], axis=-1).reshape(n, -1),
                rel_z.reshape(n, -1),
            ],
            axis=-1,
        )

    @_compiled_when_eager
    def reward(self, state: CarState, actions: Array, next_state: CarState) -> Array:
        """(N,) per-agent reward at next_state: r_goal + lambda r_bonus + lambda' r_safe.

        Agent i's share: -d(p_i, g_i), plus lambda if d(p_i, g_i) <= epsilon, minus lambda'
        for each robot or obstacle it touches; summed over agents this is the paper's reward
        except that a robot-robot contact is counted once per robot.
        """
        del state, actions  # the paper's reward depends on the reached state only
        d = jnp.linalg.norm(next_state.positions - next_state.goals, axis=-1)
        contacts = jnp.sum(self._contacts(next_state, robust=False), axis=1)
        return (
            -d
            + F32(self.bonus_weight) * (d <= self.bonus_radius)
            - F32(self.collision_weight) * contacts
        )


_TANF = (9.38540185543e-3, 3.11992232697e-3, 2.44301354525e-2, 5.34112807005e-2,
          1.33387994085e-1, 3.33331568548e-1)  # fmt: skip
"""Cephes `tanf` coefficients for |x| <= pi/4 (S. L. Moshier, Cephes Math Library)."""


def _tan_quarter_pi(x: Array) -> Array:
    """The tangent of x for |x| <= pi/4 in float32 (Cephes `tanf` without range reduction)."""
    z = x * x
    p = F32(_TANF[0])
    for c in _TANF[1:]:
        p = p * z + F32(c)
    return x + x * z * p


_SinCos = Callable[[Array], tuple[Array, Array]]

SINCOS_LIMIT = 8192.0
"""|theta| up to which the step takes sin and cos from Cephes' float32 polynomials."""
COND_MIN_AGENTS = 64
"""Batched agents from which the step branches (one `lax.cond`) instead of selecting."""

_SINF = (-1.9515295891e-4, 8.3321608736e-3, -1.6666654611e-1)
_COSF = (2.443315711809948e-5, -1.388731625493765e-3, 4.166664568298827e-2)
_PIO4F = (0.78515625, 2.4187564849853515625e-4, 3.77489497744594108e-8)
"""Cephes `sinf`/`cosf` coefficients and pi/4 in three parts (S. L. Moshier, Cephes)."""


def _sincos_poly(x: Array) -> tuple[Array, Array]:
    """The sine and cosine of x in float32 by Cephes' `sinf`/`cosf`, for |x| <= SINCOS_LIMIT only.

    |x| is reduced by the nearest even multiple j of pi/4 (Cody-Waite: pi/4 in three parts,
    the first two exact in 8 and 11 bits, so their products with an even j <= 10432 are exact),
    both polynomials run on the remainder, and the quadrant picks and signs them. Absolute
    error <= 8e-8 over the range (NumPy's float32 sin and cos: 7e-8; tests/test_world.py).
    Beyond it the reduction loses accuracy.
    """
    ax = jnp.abs(x)
    j = (ax * F32(4 / math.pi)).astype(jnp.int32)
    j = j + (j & 1)
    y = j.astype(F32)
    z = ax
    for part in _PIO4F:
        z = z - y * F32(part)
    zz = z * z
    s = F32(_SINF[0])
    for coef in _SINF[1:]:
        s = s * zz + F32(coef)
    s = s * zz * z + z
    c = F32(_COSF[0])
    for coef in _COSF[1:]:
        c = c * zz + F32(coef)
    c = c * zz * zz - F32(0.5) * zz + F32(1)
    quadrant = (j >> 1) & 3  # |x| = quadrant * pi/2 + z (mod 2 pi)
    odd = (quadrant & 1) == 1
    sin_ax = jnp.where(odd, c, s)
    sin_ax = jnp.where(quadrant >= 2, -sin_ax, sin_ax)
    cos_ax = jnp.where(odd, s, c)
    cos_ax = jnp.where((quadrant == 1) | (quadrant == 2), -cos_ax, cos_ax)
    return jnp.where(x < 0, -sin_ax, sin_ax), cos_ax


def _sincos_xla(x: Array) -> tuple[Array, Array]:
    return jnp.sin(x), jnp.cos(x)


def _sincos(x: Array) -> tuple[Array, Array]:
    """The step's sin and cos: `_sincos_poly` within SINCOS_LIMIT, XLA's beyond (and NaN)."""
    s, c = _sincos_poly(x)
    ok = jnp.abs(x) <= SINCOS_LIMIT
    return jnp.where(ok, s, jnp.sin(x)), jnp.where(ok, c, jnp.cos(x))


def _sincos_branching(x: Array) -> tuple[Array, Array]:
    """`_sincos`'s values, skipping XLA's sin and cos (one `lax.cond`) when all x are in range.

    XLA's CPU sin and cos call libm's `sincosf` element by element: in the shield's rollouts
    (`CarWorld.backup_step`, where the swerve's steering and the Euler step share one sin and
    cos) that is 7% of a batch-1 MAMPS decision (perf), and skipping it brings the README
    loop to 57 us per call against 70. The swerve's steering and `backup_step` use it; the
    world's `step` keeps `_sincos`: in a batch-1 scan of the step alone the branch makes it
    slower. Under a `vmap` that batches x the cond is `_sincos`'s select again.
    """
    in_range = jnp.all(jnp.abs(x) <= SINCOS_LIMIT)
    return jax.lax.cond(in_range, _sincos_poly, _sincos, x)


def _check(ok: bool, name: str, value: object, want: str) -> None:
    if not ok:
        raise ValueError(f"{name}={value!r} is invalid: it must be {want}.")
