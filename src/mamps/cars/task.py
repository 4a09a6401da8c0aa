"""The car world's learning task: observations, rewards, reaching and truncation."""

from __future__ import annotations

from typing import TYPE_CHECKING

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
