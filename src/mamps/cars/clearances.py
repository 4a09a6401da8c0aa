"""The car world's pair geometry: clearances, each car's view of the others, clear discs.

Agents and obstacles are tested as one (N, N + M) matrix of neighbours: row i is car i,
columns the cars and then the obstacles, with a mask that leaves out each car itself.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax.numpy as jnp
import numpy as np
from jax import Array

from mamps.cars.state import F32, CarState
from mamps.cars.trig import sincos
from mamps.geometry import pairwise

if TYPE_CHECKING:
    from mamps.cars.world import CarWorld


def clearances(world: CarWorld) -> tuple[np.ndarray, np.ndarray]:
    """Squared clearances (N + M,) to [agents..., obstacles...] and the (N, N + M) mask.

    The mask leaves out each agent itself. Agents and obstacles are tested as one
    (N, N + M) matrix of neighbours. Besides being one kernel instead of two, this avoids
    a slow path of XLA's CPU backend: the self-pairwise (N, N) kernel `p_i - p_j` of one
    array against itself runs 3-5x slower than the same work against the concatenated
    neighbours (measured at N = 64 with jax 0.10.2: 20-35 us against 6.8 us per swept
    check, obstacles included).
    """
    n, m = world.n_agents, world.n_obstacles
    clear = clear_lengths(world)
    mask = np.concatenate([~np.eye(n, dtype=bool), np.ones((n, m), bool)], axis=1)
    return clear * clear, mask


def clear_lengths(world: CarWorld) -> np.ndarray:
    """Clearances (N + M,) float32 to [agents..., obstacles...] (unsquared)."""
    return np.concatenate(
        [
            np.full(world.n_agents, world.agent_clearance, np.float32),
            np.full(world.n_obstacles, world.obstacle_clearance, np.float32),
        ]
    )


def in_car_frames(
    world: CarWorld, state: CarState
) -> tuple[np.ndarray, Array, Array, Array, Array]:
    """(mask, dx, dy, ahead, left), each (N, N + M): every other object j seen from car i.

    dx, dy: j's centre relative to car i's (exactly j - i) in the world frame; ahead and
    left: the same in car i's own frame (forward, leftward); mask: j is another car or an
    obstacle. The geometry of the swerve's steering and of `robust.swerve_determined`.
    """
    _, mask = clearances(world)
    p, th = state.positions, state.headings
    qx, qy = pairwise(p, jnp.concatenate([p, state.obstacles]))  # (N, N + M): i - j
    dx, dy = -qx, -qy
    sin, cos = (a[:, None] for a in sincos(th))
    return mask, dx, dy, cos * dx + sin * dy, -sin * dx + cos * dy


def discs_clear(world: CarWorld, state: CarState, radius: Array) -> Array:
    """bool[N]: car i's disc of `radius`_i is clear of every other car's disc and obstacle.

    Clear: farther apart than the clearance, by 1 mm per metre of |x| + |y| + radius of
    both (float32 rounding over a rollout is below 0.1 mm per metre); a non-finite gap
    (an infinite or NaN radius or position) is never clear. The rule of both
    `CarWorld.recovers_within` and `robust.clear_whatever_it_steers`.
    """
    _, mask = clearances(world)
    n, m = world.n_agents, world.n_obstacles
    p = state.positions
    objects = jnp.concatenate([p, state.obstacles])
    radii = jnp.concatenate([radius, jnp.zeros(m, F32)])
    size = jnp.sum(jnp.abs(objects), axis=1) + radii  # (N + M,): |x| + |y| + radius
    qx, qy = pairwise(p, objects)
    slack = F32(1e-3) * (1 + size[:n, None] + size[None])
    gap = radius[:, None] + radii[None] + clear_lengths(world)[None] + slack
    apart = (qx * qx + qy * qy >= gap * gap) & jnp.isfinite(gap)  # inf, NaN: not sure
    return jnp.all(apart | ~mask, axis=1)
