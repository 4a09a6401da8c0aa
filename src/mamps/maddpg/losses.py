"""MADDPG losses as pure functions; equation numbers are those of Lowe et al. (2017).

The paper: "Multi-Agent Actor-Critic for Mixed Cooperative-Competitive Environments".

Every loss is summed over agents: agent i's parameters only enter term i, so the gradient of
the sum is each agent's own gradient, and one Adam state serves the stacked ensemble.
"""

from __future__ import annotations

from typing import TypeVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from mamps.cars import CarWorld
from mamps.maddpg.buffer import Transitions
from mamps.maddpg.networks import act_batch, q_values, q_values_per_agent


def critic_targets(
    target_actors: eqx.nn.MLP,
    target_critics: eqx.nn.MLP,
    world: CarWorld,
    batch: Transitions,
    gamma: float,
    reward_scale: float = 1.0,
) -> Array:
    """Eq. (6) target: y_i = r_i + gamma Q'_i(x', a'_1..a'_N), a'_j = mu'_j(o'_j). -> (B, N).

    Episodes end only by the time limit, which the observation does not show, so every
    transition bootstraps (no terminal mask).
    """
    next_actions = act_batch(target_actors, world, batch.next_obs)
    next_q = q_values(target_critics, world, batch.next_obs, next_actions)
    return jax.lax.stop_gradient(reward_scale * batch.rewards + gamma * next_q)


def critic_loss(critics: eqx.nn.MLP, targets: Array, world: CarWorld, batch: Transitions) -> Array:
    """Eq. (6): L(theta_i) = E[(Q_i(x, a_1..a_N) - y_i)^2], summed over agents i."""
    q = q_values(critics, world, batch.obs, batch.actions)
    return jnp.sum(jnp.mean((q - targets) ** 2, axis=0))


def actor_loss(
    actors: eqx.nn.MLP, critics: eqx.nn.MLP, world: CarWorld, batch: Transitions
) -> Array:
    """Eq. (5) as a loss: -E[Q_i(x, a_1..mu_i(o_i)..a_N)] summed over agents i.

    Critic i sees the replayed actions of the other agents and agent i's current policy
    action, as in the paper's deterministic policy gradient.
    """
    n = world.n_agents
    mu = act_batch(actors, world, batch.obs)  # (B, N, 2)
    own = jnp.eye(n, dtype=bool)[None, :, :, None]  # [critic i, slot j]: j == i
    joint = jnp.where(own, mu[:, None], batch.actions[:, None])  # (B, N critics, N slots, 2)
    q = q_values_per_agent(critics, world, batch.obs, joint)
    return -jnp.sum(jnp.mean(q, axis=0))


M = TypeVar("M", bound=eqx.Module)


def soft_update(target: M, online: M, tau: float) -> M:
    """Polyak averaging of every array leaf: theta' <- tau theta + (1 - tau) theta'."""
    return jax.tree.map(
        lambda t, o: tau * o + (1 - tau) * t if eqx.is_array(t) else t, target, online
    )
