"""Hand-built car-world situations from the paper, for tests, figures and demos.

`fig2_state` and `fig2_actions` build the situation of the paper's Fig. 2: three cars, the
middle one about to hit an obstacle under its learned action. The naive shield sends all
three to the backup; MAMPS switches the middle car, then the car behind it (the middle car's
backup would now make that car run into it), and leaves the left-most car on its learned
action. The layout is worked out for the world's own backup (`CarWorld.backup_policy`), so
these decisions hold under the paper's straight braking and under the swerve alike.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from mamps.cars import CarState, CarWorld
from mamps.shield import Shield

_SPEED = 1.0
"""Speed of the middle car and the car behind it."""
_MIDDLE = 0.35
"""x of the middle car; the lane is y = 0 and the lane cars drive towards -x."""
_SPARE_OBSTACLES = ((-0.6, -0.7), (0.6, -0.7), (0.6, 0.7), (0.0, 0.75))
"""Where obstacles beyond the first go, clear of every car's path."""
_FAR = 1.0
"""Gap that puts the car behind out of the middle car's way while its distance is searched."""
_TOLERANCE = 1e-6
"""Bisection stops when the bracket is this narrow (a few float32 ulps at these distances)."""

_Test = Callable[[float], bool]


def fig2_state(world: CarWorld) -> CarState:
    """The start of Fig. 2 for a 3-agent world with 1 to 4 obstacles and the paper's arena.

    Agents, left to right: 0 drives up, clear of everything; 1 (middle) and 2 (right) drive
    left in one lane at the same speed, 2 following 1, towards the obstacle. The obstacle's
    distance and the gap are found with the shield's own recoverability check under the
    world's backup, each in the middle of the window where the decisions of Fig. 2 hold:

    - the obstacle, between the nearest distance at which the middle car is recoverable if it
      takes the backup now and the nearest at which it is after its learned step;
    - the gap, between the nearest at which both lane cars are recoverable on the backup and
      the nearest at which the car behind is recoverable after its learned step while the
      middle car takes the backup.

    So every decision holds with a slack of half its window. Under the brake these are the
    Euler braking distances (the obstacle (short + long) / 2 beyond the clearance, the gap
    (long - short) / 2 beyond it, short and long the distances covered braking now and one
    step later). Raises ValueError if this world has no such layout.
    """
    _check_world(world)
    to_obstacle, gap = _layout(world)
    agents, goals, obstacles = _arrays(world, to_obstacle, gap)
    return world.make_state(agents, goals, obstacles)


def fig2_actions(world: CarWorld) -> Array:
    """The learned actions of Fig. 2: (3, 2) [accel, steer], every car speeding up, straight."""
    _check_world(world)
    return jnp.asarray(
        [[0.5 * world.max_accel, 0.0], [world.max_accel, 0.0], [world.max_accel, 0.0]],
        jnp.float32,
    )


def _arrays(world: CarWorld, to_obstacle: Array | float, gap: Array | float) -> tuple[Array, ...]:
    """(agents, goals, obstacles) of Fig. 2 with the given distances (traceable)."""
    f32 = jnp.float32
    agents = jnp.asarray(
        [
            [-0.7, 0.4, 0.5, math.pi / 2],
            [_MIDDLE, 0.0, _SPEED, math.pi],
            [_MIDDLE, 0.0, _SPEED, math.pi],
        ],
        f32,
    )
    agents = agents.at[2, 0].add(jnp.asarray(gap, f32))
    obstacles = jnp.asarray([(_MIDDLE, 0.0), *_SPARE_OBSTACLES[: world.n_obstacles - 1]], f32)
    obstacles = obstacles.at[0, 0].add(-jnp.asarray(to_obstacle, f32))
    goals = jnp.asarray([[-0.7, 0.8], [-0.8, -0.3], [0.1, -0.4]], f32)
    return agents, goals, obstacles


@functools.cache
def _layout(world: CarWorld) -> tuple[float, float]:
    """(obstacle distance, gap) of Fig. 2 for this world: the middles of the two windows."""
    recoverable = _recoverable(world)

    def window(name: str, lo: float, hi: float, backup_first: _Test, learned_first: _Test) -> float:
        near, far = _bisect(backup_first, lo, hi, name), _bisect(learned_first, lo, hi, name)
        if not near < far:
            raise ValueError(
                f"this world has no Fig. 2 layout: the {name} from which the learned step is "
                f"recoverable ({far:.6f}) is not beyond the one from which the backup is "
                f"({near:.6f}); world: {world}."
            )
        return (near + far) / 2

    def middle_car(first: tuple[bool, bool, bool]) -> _Test:
        return lambda d: bool(recoverable(d, _FAR, np.array(first))[1])

    lo = world.obstacle_clearance / 2  # the middle car starts in contact
    hi = _MIDDLE + world.arena_half_width - world.obstacle_radius  # the arena's edge
    to_obstacle = window(
        "obstacle distance",
        lo,
        hi,
        middle_car((True, False, False)),
        middle_car((True, True, False)),
    )

    def both_on_backup(g: float) -> bool:
        return bool(np.all(recoverable(to_obstacle, g, np.array([True, False, False]))[1:]))

    def behind_learned(g: float) -> bool:
        return bool(recoverable(to_obstacle, g, np.array([True, False, True]))[2])

    gap = window("gap", world.agent_clearance / 2, _FAR, both_on_backup, behind_learned)
    return to_obstacle, gap


def _recoverable(world: CarWorld) -> Callable[[float, float, np.ndarray], np.ndarray]:
    """(to_obstacle, gap, b) -> eta: the shield's check of configuration b at that layout."""
    check = Shield(world, "none")
    learned = fig2_actions(world)

    @jax.jit
    def eta(to_obstacle: Array, gap: Array, use_learned: Array) -> Array:
        agents, goals, obstacles = _arrays(world, to_obstacle, gap)
        state = CarState(
            agents=agents,
            goals=goals,
            obstacles=obstacles,
            t=jnp.asarray(0, jnp.int32),
            invalid_action=jnp.zeros(world.n_agents, bool),
            steer=world.initial_steer(),
        )
        proposed = jnp.where(use_learned[:, None], learned, world.backup(state))
        return check(state, proposed)[1].recoverable

    return lambda d, g, b: np.asarray(eta(jnp.float32(d), jnp.float32(g), jnp.asarray(b)))


def _bisect(ok: _Test, lo: float, hi: float, name: str) -> float:
    """The boundary of `ok` on [lo, hi] (false at lo, true at hi), to within _TOLERANCE."""
    if ok(lo) or not ok(hi):
        raise ValueError(
            f"this world has no Fig. 2 layout: no {name} between {lo:.3f} and {hi:.3f} "
            "separates the recoverable from the irrecoverable."
        )
    while hi - lo > _TOLERANCE:
        mid = (lo + hi) / 2
        lo, hi = (lo, mid) if ok(mid) else (mid, hi)
    return hi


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
