"""ORCA for the car world, through the RVO2 library.

ORCA: van den Berg, Guy, Lin and Manocha, "Reciprocal n-body collision avoidance", ISRR
2009; RVO2 is its authors' library, here through its Python bindings, the `pyrvo` package.

Each decision builds an RVO2 simulator of the current scene and runs its one ORCA step:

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
episode program like the others. RVO2 reports no infeasibility (it falls back to the
velocity that least violates the constraints), so `certified` is always False.
"""

from __future__ import annotations

import math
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


def orca_velocities(
    params: OrcaParameters,
    positions: np.ndarray,
    velocities: np.ndarray,
    preferred: np.ndarray,
    obstacles: np.ndarray,
) -> np.ndarray:
    """(N, 2) float32: RVO2's ORCA velocities for one scene (NumPy, on the host)."""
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
    for p, v, w in zip(
        np.asarray(positions, np.float64),
        np.asarray(velocities, np.float64),
        np.asarray(preferred, np.float64),
        strict=True,
    ):
        i = sim.add_agent((float(p[0]), float(p[1])))
        sim.set_agent_velocity(i, (float(v[0]), float(v[1])))
        sim.set_agent_pref_velocity(i, (float(w[0]), float(w[1])))
    sim.do_step()
    out = [sim.get_agent_velocity(i).to_tuple() for i in range(len(positions))]
    return np.asarray(out, np.float32).reshape(len(positions), 2)


def _batched(params: OrcaParameters, *arrays: np.ndarray) -> np.ndarray:
    """`orca_velocities` over the leading axes the arrays share (broadcast)."""
    cores = [a.shape[-2:] for a in arrays]
    batch = np.broadcast_shapes(*(a.shape[:-2] for a in arrays))
    flat = [
        np.broadcast_to(a, batch + c).reshape(-1, *c) for a, c in zip(arrays, cores, strict=True)
    ]
    out = np.stack([orca_velocities(params, *scene) for scene in zip(*flat, strict=True)])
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
    """

    world: CarWorld = eqx.field(static=True)

    def __init__(self, world: CarWorld) -> None:
        if not isinstance(world, CarWorld):
            raise ValueError(f"world={world!r}: the ORCA filter needs a mamps CarWorld.")
        _require_pyrvo()
        self.world = world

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
        shape = jax.ShapeDtypeStruct((self.world.n_agents, 2), jnp.float32)

        def host(*arrays: Any) -> np.ndarray:
            return _batched(params, *(np.asarray(a) for a in arrays))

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
