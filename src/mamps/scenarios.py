"""Hand-built car-world situations from the paper, for tests, figures and demos.

`fig2_state` and `fig2_actions` build the situation of the paper's Fig. 2: three cars, the
middle one about to hit an obstacle under its learned action. The naive shield sends all
three to the backup; MAMPS switches the middle car, then the car behind it (its braking
would now make that car run into it), and leaves the left-most car on its learned action.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
from jax import Array

from mamps.cars import CarState, CarWorld

_SPEED = 1.0
"""Speed of the middle car and the car behind it."""
_SPARE_OBSTACLES = ((-0.6, -0.7), (0.6, -0.7), (0.6, 0.7), (0.0, 0.75))
"""Where obstacles beyond the first go, clear of every car's path."""


def fig2_state(world: CarWorld) -> CarState:
    """The start of Fig. 2 for a 3-agent world with 1 to 4 obstacles and the paper's arena.

    Agents, left to right: 0 drives up, clear of everything; 1 (middle) and 2 (right) drive
    left in one lane at the same speed, 2 following 1, towards the obstacle. Distances are
    worked out from the world's dt, max_accel and clearances with the Euler braking distance,
    so that every decision of Fig. 2 holds with a slack of half the difference between
    braking now and braking one step later.
    """
    _check_world(world)
    short, long = _braking_distance(world, -1.0), _braking_distance(world, +1.0)
    to_obstacle = world.obstacle_clearance + (short + long) / 2
    gap = world.agent_clearance + (long - short) / 2
    middle = 0.35
    agents = [
        [-0.7, 0.4, 0.5, math.pi / 2],
        [middle, 0.0, _SPEED, math.pi],
        [middle + gap, 0.0, _SPEED, math.pi],
    ]
    obstacles = [(middle - to_obstacle, 0.0), *_SPARE_OBSTACLES[: world.n_obstacles - 1]]
    goals = [[-0.7, 0.8], [-0.8, -0.3], [0.1, -0.4]]
    return world.make_state(jnp.asarray(agents), jnp.asarray(goals), jnp.asarray(obstacles))


def fig2_actions(world: CarWorld) -> Array:
    """The learned actions of Fig. 2: (3, 2) [accel, steer], every car speeding up, straight."""
    _check_world(world)
    return jnp.asarray(
        [[0.5 * world.max_accel, 0.0], [world.max_accel, 0.0], [world.max_accel, 0.0]],
        jnp.float32,
    )


def _braking_distance(world: CarWorld, first_accel: float) -> float:
    """Distance the middle car covers from the start until it stops, braking from step 2 on.

    Its first action accelerates by `first_accel * max_accel` (learned: +1, backup: -1); the
    Euler position update uses the speed before the speed update.
    """
    dv = world.max_accel * world.dt
    v = min(max(_SPEED + first_accel * dv, 0.0), world.max_speed)
    travel = _SPEED * world.dt
    while v > 0:
        travel += v * world.dt
        v -= dv
    return travel


def _check_world(world: CarWorld) -> None:
    if world.n_agents != 3 or not 1 <= world.n_obstacles <= len(_SPARE_OBSTACLES) + 1:
        raise ValueError(
            f"Fig. 2 needs n_agents=3 and 1 to {len(_SPARE_OBSTACLES) + 1} obstacles; this "
            f"world has n_agents={world.n_agents}, n_obstacles={world.n_obstacles}."
        )
    if world.max_speed < _SPEED + world.max_accel * world.dt or world.arena_half_width < 1.0:
        raise ValueError(
            "Fig. 2 is laid out for the paper's arena (arena_half_width >= 1) and cars that "
            f"can exceed speed {_SPEED}; got arena_half_width={world.arena_half_width}, "
            f"max_speed={world.max_speed}."
        )
