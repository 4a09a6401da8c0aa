"""The car world's learning task: observations, rewards, reaching and truncation."""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from mamps.cars.safety import contacts
from mamps.cars.state import F32, CarState

if TYPE_CHECKING:
    from mamps.cars.world import CarWorld


def reached(world: CarWorld, state: CarState) -> Array:
    """bool[N]: d(p_i, g_i) <= r_robot + r_goal."""
    d_sq = jnp.sum((state.positions - state.goals) ** 2, axis=-1)
    return d_sq <= F32(world.robot_radius + world.goal_radius) ** 2


def truncated(world: CarWorld, state: CarState) -> Array:
    """bool: the episode has run `episode_steps` steps."""
    return state.t >= world.episode_steps


def observe(world: CarWorld, state: CarState) -> Array:
    """(N, obs_dim) egocentric per-agent features (MPE's, relative to the agent).

    Agent i sees [v_i, cos th_i, sin th_i, x_i, y_i] and then, in the frame named by
    `observation_frame` ("body": x ahead, y to the left; "world": MPE's axes):
    g_i - p_i; for every other agent j in index order p_j - p_i and vel_j - vel_i;
    z_k - p_i for every obstacle.
    """
    p, v, th = state.positions, state.speeds, state.headings
    cos, sin = jnp.cos(th), jnp.sin(th)
    vel = v[:, None] * jnp.stack([cos, sin], axis=-1)
    n = world.n_agents
    others = np.array([[j for j in range(n) if j != i] for i in range(n)], np.int32)
    others = others.reshape(n, n - 1)

    def body_frame(vec: Array) -> Array:  # (N, K, 2) world-frame vectors of agent i
        if world.observation_frame == "world":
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


GOAL_RANGE = 2.0
"""The local observation's goal distance is clipped here (m), so that a goal farther than in
the worlds a policy was trained in looks like one at this distance, straight ahead or not."""
OWN_FEATURES = 6
"""Leading features of a local observation: v, cos th, sin th, the goal's direction (2) and
its clipped distance."""
CAR_SLOT = 5
"""Features of one car slot of a local observation: relative position (2), relative
velocity (2), mask."""
OBSTACLE_SLOT = 3
"""Features of one obstacle slot of a local observation: relative position (2), mask."""


def local_obs_dim(k: int) -> int:
    """Per-car size of the local observation with `k` car and `k` obstacle slots."""
    return OWN_FEATURES + k * (CAR_SLOT + OBSTACLE_SLOT)


def nearest(d_sq: Array, k: int, radius: float) -> tuple[Array, Array]:
    """(index (N, k) int32, mask (N, k) bool) of the k smallest entries of each row of d_sq.

    Nearest first (ties by index); a slot is masked out where its squared distance exceeds
    radius^2 or the row has fewer than k columns (its index is then 0).
    """
    n, cols = d_sq.shape
    take = min(k, cols)
    if take == 0:
        return jnp.zeros((n, k), jnp.int32), jnp.zeros((n, k), bool)
    neg, idx = jax.lax.top_k(-d_sq, take)
    mask = -neg <= F32(radius) ** 2
    pad = k - take
    idx = jnp.pad(idx.astype(jnp.int32), ((0, 0), (0, pad)))
    mask = jnp.pad(mask, ((0, 0), (0, pad)))
    return idx, mask


def squared_distances(a: Array, b: Array) -> Array:
    """(len(a), len(b)) squared distances between two point sets (N, 2) and (M, 2).

    Written per coordinate: XLA's CPU reduction over a trailing axis of 2 is ~50x slower at
    N = M = 1,024.
    """
    dx = a[:, 0][:, None] - b[:, 0][None]
    dy = a[:, 1][:, None] - b[:, 1][None]
    return dx * dx + dy * dy


def observe_local(world: CarWorld, state: CarState) -> Array:
    """(N, local_obs_dim(K)) each car's view of its neighbourhood, the same size at every N.

    Car i sees [v_i, cos th_i, sin th_i], the unit vector towards its goal and the goal's
    distance clipped to GOAL_RANGE; then, for its K = `observed_neighbours` nearest other
    cars within `sensing_radius` (nearest first), p_j - p_i, vel_j - vel_i and a mask of 1;
    then for its K nearest obstacles within the radius z_k - p_i and a mask of 1. Vectors are
    in the frame of `observation_frame`; an empty slot (nothing that near) is all zeros. It
    depends on the other cars and obstacles as a set: their index order changes nothing but
    the order among exactly equidistant ones.
    """
    p, v, th = state.positions, state.speeds, state.headings
    cos, sin = jnp.cos(th), jnp.sin(th)
    vel = v[:, None] * jnp.stack([cos, sin], axis=-1)
    n, k = world.n_agents, world.observed_neighbours

    def frame(vec: Array) -> Array:  # (N, K, 2) world-frame vectors of car i
        if world.observation_frame == "world":
            return vec
        fwd = cos[:, None] * vec[..., 0] + sin[:, None] * vec[..., 1]
        left = -sin[:, None] * vec[..., 0] + cos[:, None] * vec[..., 1]
        return jnp.stack([fwd, left], axis=-1)

    to_goal = state.goals - p
    goal_dist = jnp.sqrt(jnp.sum(to_goal**2, axis=-1))
    goal_dir = frame((to_goal / jnp.maximum(goal_dist, F32(1e-6))[:, None])[:, None])[:, 0]

    d_cars = squared_distances(p, p)
    d_cars = jnp.where(jnp.eye(n, dtype=bool), jnp.inf, d_cars)
    car_idx, car_mask = nearest(d_cars, k, world.sensing_radius)  # self: inf, masked
    rel_p = frame(p[car_idx] - p[:, None])
    rel_v = frame(vel[car_idx] - vel[:, None])
    cars = jnp.concatenate([rel_p, rel_v, jnp.ones((n, k, 1), F32)], axis=-1)
    cars = jnp.where(car_mask[..., None], cars, 0.0)

    z = state.obstacles
    d_obs = squared_distances(p, z)  # (N, M)
    obs_idx, obs_mask = nearest(d_obs, k, world.sensing_radius)
    rel_z = frame(z[obs_idx] - p[:, None]) if world.n_obstacles else jnp.zeros((n, k, 2), F32)
    obstacles = jnp.concatenate([rel_z, jnp.ones((n, k, 1), F32)], axis=-1)
    obstacles = jnp.where(obs_mask[..., None], obstacles, 0.0)
    return jnp.concatenate(
        [
            v[:, None],
            cos[:, None],
            sin[:, None],
            goal_dir,
            jnp.minimum(goal_dist, F32(GOAL_RANGE))[:, None],
            cars.reshape(n, -1),
            obstacles.reshape(n, -1),
        ],
        axis=-1,
    )


def reward(world: CarWorld, next_state: CarState) -> Array:
    """(N,) per-agent reward at next_state: r_goal + lambda r_bonus + lambda' r_safe.

    Agent i's share: -d(p_i, g_i), plus lambda if d(p_i, g_i) <= epsilon, minus lambda'
    for each robot or obstacle it touches; summed over agents this is the paper's reward
    except that a robot-robot contact is counted once per robot.
    """
    d = jnp.linalg.norm(next_state.positions - next_state.goals, axis=-1)
    touching = jnp.sum(contacts(world, next_state, inflated=False), axis=1)
    return (
        -d
        + F32(world.bonus_weight) * (d <= world.bonus_radius)
        - F32(world.collision_weight) * touching
    )
