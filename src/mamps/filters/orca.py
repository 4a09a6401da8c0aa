"""ORCA for the car world, through the RVO2 library.

ORCA: van den Berg, Guy, Lin and Manocha, "Reciprocal n-body collision avoidance", ISRR
2009; RVO2 is its authors' library, here through its Python bindings, the `pyrvo` package.

Each decision runs one ORCA step of an RVO2 simulator of the current scene:

- each car is an agent, a disc of radius robot_radius + margin / 2 (two cars then keep the
  world's car clearance 2 r + m apart), at its position, with its current velocity
  v (cos theta, sin theta) and as preferred velocity the one the policy intends: the speed
  and heading after one step of the proposed action (`CarWorld.step`, the world's one
  dynamics; a non-finite proposal is the brake the step executes);
- each obstacle is an RVO2 polygon obstacle (ORCA takes all the responsibility for those),
  the regular `POLYGON_SIDES`-gon circumscribing the disc of radius obstacle_radius +
  margin / 2;
- ORCA's new velocity u of each car is tracked by the car's own controls within its limits,
  in one step where the limits allow: the heading error e = wrap(angle(u) - theta) asks for
  the turn rate e / dt, so steer = atan(L e / (v dt)) clipped to the steering box (the
  bicycle's curvature limit tan(max_steer) / L); the speed target is |u| where |e| <= pi/2
  and 0 beyond (a car that cannot reverse stops rather than drive away from u), and asks
  for accel = (target - v) / dt, clipped to the acceleration box. Where ORCA returns the
  preferred velocity, this gives back the proposed action.

The RVO2 call runs on the host through `jax.pure_callback` (vmap_method "expand_dims": a
batch of episodes is one call, which loops over it), so the filter sits inside the jitted
episode program like the others. Each compiled program keeps one simulator per obstacle
layout (`KeptSimulators`): an episode's later decisions only place its agents, and give the
velocities a fresh simulator of the scene gives. RVO2 reports no infeasibility (it falls back to the
velocity that least violates the constraints), so `certified` is always False.
"""

from __future__ import annotations

import functools
import math
import threading
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from mamps.cars import CarState, CarWorld
from mamps.filters.common import FilterInfo, executed_as_proposed, prepare

POLYGON_SIDES = 8
"""Sides of the polygon that stands for an obstacle's disc."""
TIME_HORIZON = 1.0
"""ORCA's time horizon tau for other cars (s): velocities are collision-free for this long."""
TIME_HORIZON_OBSTACLES = 0.5
"""ORCA's time horizon for obstacles (s)."""
NEIGHBOUR_DISTANCE = 3.0
"""Other cars and obstacles within this distance (m) of a car's centre are considered."""
MAX_NEIGHBOURS = 10
"""At most this many nearest other cars are considered."""
KEPT_OBJECTS = 2**18
"""Agents and obstacle vertices of the simulators a compiled program keeps, in all (about
200 bytes each: some 50 MB; 7,000 scenes of 4 cars and 4 obstacles, 113 of 256 and 256)."""


class OrcaParameters(eqx.Module):
    """The RVO2 simulator's parameters for one world (see the module)."""

    time_step: float
    neighbour_distance: float
    max_neighbours: int
    time_horizon: float
    time_horizon_obstacles: float
    radius: float
    max_speed: float
    obstacle_radius: float
    sides: int


def parameters(world: CarWorld) -> OrcaParameters:
    """The RVO2 parameters this library uses for `world`."""
    return OrcaParameters(
        time_step=world.dt,
        neighbour_distance=NEIGHBOUR_DISTANCE,
        max_neighbours=MAX_NEIGHBOURS,
        time_horizon=TIME_HORIZON,
        time_horizon_obstacles=TIME_HORIZON_OBSTACLES,
        radius=world.robot_radius + world.margin / 2,
        max_speed=world.max_speed,
        obstacle_radius=world.obstacle_radius + world.margin / 2,
        sides=POLYGON_SIDES,
    )


def obstacle_polygon(centre: np.ndarray, radius: float, sides: int) -> list[tuple[float, float]]:
    """Counter-clockwise vertices of the regular polygon circumscribing a disc (RVO2's order)."""
    outer = radius / math.cos(math.pi / sides)
    return [
        (
            float(centre[0] + outer * math.cos(2 * math.pi * k / sides)),
            float(centre[1] + outer * math.sin(2 * math.pi * k / sides)),
        )
        for k in range(sides)
    ]


def new_simulator(params: OrcaParameters, obstacles: np.ndarray, agents: int) -> Any:
    """An RVO2 simulator with `obstacles` (M, 2) processed and `agents` agents (at the origin)."""
    import pyrvo

    sim = pyrvo.RVOSimulator(
        params.time_step,
        params.neighbour_distance,
        params.max_neighbours,
        params.time_horizon,
        params.time_horizon_obstacles,
        params.radius,
        params.max_speed,
    )
    for centre in np.asarray(obstacles, np.float64):
        sim.add_obstacle(obstacle_polygon(centre, params.obstacle_radius, params.sides))
    if len(obstacles):
        sim.process_obstacles()
    for _ in range(agents):
        sim.add_agent((0.0, 0.0))
    return sim


def decide(
    sim: Any, positions: np.ndarray, velocities: np.ndarray, preferred: np.ndarray
) -> np.ndarray:
    """(N, 2) float32: the ORCA step of `sim`'s N agents placed at this scene (NumPy, host).

    Sets every agent's position, velocity and preferred velocity, so the result does not
    depend on what the simulator decided before: RVO2 recomputes each agent's neighbours and
    ORCA lines at every step, and keeps only the obstacles it processed.
    """
    n = len(positions)
    rows = np.concatenate(
        [np.asarray(a, np.float64).reshape(n, 2) for a in (positions, velocities, preferred)], 1
    ).tolist()
    for i, (px, py, vx, vy, wx, wy) in enumerate(rows):
        sim.set_agent_position(i, (px, py))
        sim.set_agent_velocity(i, (vx, vy))
        sim.set_agent_pref_velocity(i, (wx, wy))
    sim.do_step()
    out = [sim.get_agent_velocity(i).to_tuple() for i in range(n)]
    return np.asarray(out, np.float32).reshape(n, 2)


def orca_velocities(
    params: OrcaParameters,
    positions: np.ndarray,
    velocities: np.ndarray,
    preferred: np.ndarray,
    obstacles: np.ndarray,
) -> np.ndarray:
    """(N, 2) float32: RVO2's ORCA velocities for one scene, from a fresh simulator."""
    sim = new_simulator(params, obstacles, len(positions))
    return decide(sim, positions, velocities, preferred)


class KeptSimulators:
    """RVO2 simulators kept across decisions, one per obstacle layout: `kept(scene...)`.

    An episode's obstacles do not move, so its decisions after the first reuse the simulator
    whose obstacles RVO2 has processed (building the obstacle tree is most of a fresh
    simulator's cost: about 0.35 s for 256 obstacles) and only place the agents (`decide`).
    The velocities are those of a fresh simulator of the same scene. The least recently used
    simulators go beyond `objects` agents and obstacle vertices in all (one is always kept).
    """

    def __init__(self, params: OrcaParameters, objects: int = KEPT_OBJECTS) -> None:
        self.params = params
        self.objects = objects
        self._sims: OrderedDict[tuple[int, bytes], Any] = OrderedDict()
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._sims)

    def __call__(
        self,
        positions: np.ndarray,
        velocities: np.ndarray,
        preferred: np.ndarray,
        obstacles: np.ndarray,
    ) -> np.ndarray:
        """(N, 2) float32: the ORCA velocities of one scene (as `orca_velocities`)."""
        obstacles = np.ascontiguousarray(obstacles, np.float64)
        n = len(positions)
        key = (n, obstacles.tobytes())
        with self._lock:
            sim = self._sims.pop(key, None)
            if sim is None:
                sim = new_simulator(self.params, obstacles, n)
                size = n + len(obstacles) * self.params.sides
                while self._sims and (len(self._sims) + 1) * size > self.objects:
                    self._sims.popitem(last=False)
            self._sims[key] = sim
            return decide(sim, positions, velocities, preferred)


def _batched(scenes: Callable[..., np.ndarray], *arrays: np.ndarray) -> np.ndarray:
    """The scenes' ORCA velocities over the leading axes the arrays share (broadcast)."""
    cores = [a.shape[-2:] for a in arrays]
    batch = np.broadcast_shapes(*(a.shape[:-2] for a in arrays))
    flat = [
        np.broadcast_to(a, batch + c).reshape(-1, *c) for a, c in zip(arrays, cores, strict=True)
    ]
    out = np.stack([scenes(*scene) for scene in zip(*flat, strict=True)])
    return out.reshape(*batch, arrays[0].shape[-2], 2)


def _wrap(angle: Array) -> Array:
    return (angle + jnp.pi) % (2 * jnp.pi) - jnp.pi


def track(world: CarWorld, state: CarState, velocity: Array) -> Array:
    """Actions (N, 2) that track the velocities (N, 2) within the limits (see the module)."""
    v, theta = state.speeds, state.headings
    speed = jnp.linalg.norm(velocity, axis=-1)
    moving = speed > 1e-6
    error = jnp.where(moving, _wrap(jnp.arctan2(velocity[:, 1], velocity[:, 0]) - theta), 0.0)
    target = jnp.where(jnp.abs(error) <= jnp.pi / 2, speed, 0.0)
    accel = jnp.clip((target - v) / world.dt, -world.max_accel, world.max_accel)
    steer = jnp.arctan2(world.wheelbase * error, jnp.maximum(v, 1e-6) * world.dt)
    steer = jnp.clip(steer, -world.max_steer, world.max_steer)
    return jnp.stack([accel, steer], axis=-1).astype(jnp.float32)


class OrcaFilter(eqx.Module):
    """ORCA through RVO2: `actions, info = orca(state, proposed)` (see the module).

    Attributes:
        world: The car world whose cars it filters (static).
        keep: Keep one simulator per obstacle layout across decisions (`KeptSimulators`);
            False builds a fresh simulator at every decision (the same velocities, slower:
            the reference the benchmark times).
    """

    world: CarWorld = eqx.field(static=True)
    keep: bool = eqx.field(static=True)

    def __init__(self, world: CarWorld, keep: bool = True) -> None:
        if not isinstance(world, CarWorld):
            raise ValueError(f"world={world!r}: the ORCA filter needs a mamps CarWorld.")
        _require_pyrvo()
        self.world = world
        self.keep = bool(keep)

    def velocities(self, state: CarState, proposed: Array) -> tuple[Array, Array]:
        """(preferred, ORCA) velocities (N, 2) for `proposed` at `state`."""
        proposed, _ = prepare(self.world, proposed)
        intended = self.world.step(state, proposed).agents
        heading = jnp.stack([jnp.cos(intended[:, 3]), jnp.sin(intended[:, 3])], -1)
        preferred = intended[:, 2:3] * heading
        current = state.speeds[:, None] * jnp.stack(
            [jnp.cos(state.headings), jnp.sin(state.headings)], -1
        )
        params = parameters(self.world)
        # one set of kept simulators per compiled program
        scenes = KeptSimulators(params) if self.keep else functools.partial(orca_velocities, params)
        shape = jax.ShapeDtypeStruct((self.world.n_agents, 2), jnp.float32)

        def host(*arrays: Any) -> np.ndarray:
            return _batched(scenes, *(np.asarray(a) for a in arrays))

        orca = jax.pure_callback(
            host,
            shape,
            state.positions,
            current,
            preferred,
            state.obstacles,
            vmap_method="expand_dims",
        )
        return preferred, orca

    def __call__(self, state: CarState, proposed: Array) -> tuple[Array, FilterInfo]:
        """The filtered actions (N, 2) for `proposed` at `state`, and what was done."""
        _, orca = self.velocities(state, proposed)
        actions = track(self.world, state, orca)
        n = self.world.n_agents
        return actions, FilterInfo(
            use_learned=executed_as_proposed(self.world, state, proposed, actions),
            certified=jnp.asarray(False),
            iterations=jnp.asarray(1, jnp.int32),
            feasible=jnp.zeros(n, bool),
        )


def _require_pyrvo() -> None:
    try:
        import pyrvo  # noqa: F401
    except ImportError:
        raise ValueError(
            "method='orca' needs the RVO2 bindings: pip install pyrvo (or make install)."
        ) from None
