"""Actors and centralised critics, one per agent, stacked as vmapped equinox ensembles.

Agent i's networks are slice i of every leaf, so N agents cost one vmapped call, not a
Python loop. Observations and actions are scaled by fixed world-derived constants so that
every input is of order one.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from mamps.cars import CarWorld
from mamps.maddpg.config import TrainConfig


def obs_scale(world: CarWorld) -> Array:
    """(obs_dim,) divisors that bring each observation feature to order one (see observe)."""
    w, v = world.arena_half_width, world.max_speed
    scale = [v, 1.0, 1.0, w, w, w, w]
    scale += [w, w, v, v] * (world.n_agents - 1)
    scale += [w, w] * world.n_obstacles
    return jnp.asarray(np.asarray(scale, np.float32))


def action_scale(world: CarWorld) -> Array:
    """(2,) half-ranges of the actions: [max_accel, max_steer]."""
    return jnp.asarray([world.max_accel, world.max_steer], jnp.float32)


def _mlp(key: Array, in_size: int, out_size: int, cfg: TrainConfig) -> eqx.nn.MLP:
    return eqx.nn.MLP(
        in_size, out_size, cfg.hidden_width, cfg.hidden_layers, activation=jax.nn.relu, key=key
    )


def ego_order(n_agents: int) -> np.ndarray:
    """(N, N) agent orders: row i is [i, then the others in index order] (as in observe)."""
    return np.array(
        [[i] + [j for j in range(n_agents) if j != i] for i in range(n_agents)], np.int32
    )


def _members(cfg: TrainConfig, world: CarWorld) -> int:
    return 1 if cfg.share_networks else world.n_agents


def per_agent(ensemble: eqx.nn.MLP, n_agents: int) -> eqx.nn.MLP:
    """The ensemble with one member per agent (a shared network is broadcast N times)."""
    return jax.tree.map(
        lambda x: jnp.broadcast_to(x, (n_agents,) + x.shape[1:]) if eqx.is_array(x) else x, ensemble
    )


def init_actors(key: Array, world: CarWorld, cfg: TrainConfig) -> eqx.nn.MLP:
    """Stacked actors o_i -> pre-tanh action (leading axis N, or 1 with shared networks)."""
    keys = jax.random.split(key, _members(cfg, world))
    return eqx.filter_vmap(lambda k: _mlp(k, world.obs_dim, world.action_dim, cfg))(keys)


def init_critics(key: Array, world: CarWorld, cfg: TrainConfig) -> eqx.nn.MLP:
    """Stacked centralised critics Q_i(o_i, o_-i, a_i, a_-i) -> scalar (leading axis N or 1).

    Critic i sees the joint observation and action in agent i's order (itself first), so one
    shared critic can serve every agent.
    """
    keys = jax.random.split(key, _members(cfg, world))
    joint = world.n_agents * (world.obs_dim + world.action_dim)
    return eqx.filter_vmap(lambda k: _mlp(k, joint, 1, cfg))(keys)


def act(actors: eqx.nn.MLP, world: CarWorld, obs: Array) -> Array:
    """Deterministic actions mu_i(o_i) for one joint observation: (N, obs_dim) -> (N, 2)."""
    members = per_agent(actors, world.n_agents)
    raw = eqx.filter_vmap(lambda m, o: m(o))(members, obs / obs_scale(world))
    return jnp.tanh(raw) * action_scale(world)


def act_batch(actors: eqx.nn.MLP, world: CarWorld, obs: Array) -> Array:
    """`act` over a leading batch axis: (B, N, obs_dim) -> (B, N, 2)."""
    return jax.vmap(lambda o: act(actors, world, o))(obs)


def q_values(critics: eqx.nn.MLP, world: CarWorld, obs: Array, actions: Array) -> Array:
    """Every agent's Q_i of joint observations (B, N, obs_dim) and actions (B, N, 2): (B, N)."""
    joint = jnp.broadcast_to(
        actions[:, None], (actions.shape[0], world.n_agents) + actions.shape[1:]
    )
    return q_values_per_agent(critics, world, obs, joint)


def q_values_per_agent(critics: eqx.nn.MLP, world: CarWorld, obs: Array, actions: Array) -> Array:
    """Q_i(x, a^(i)) where critic i sees its own joint actions a^(i): actions (B, N, N, 2)."""
    order = jnp.asarray(ego_order(world.n_agents))
    b = obs.shape[0]
    scaled_obs = obs / obs_scale(world)

    def one_critic(critic: eqx.nn.MLP, a: Array, idx: Array) -> Array:
        x = jnp.concatenate(
            [scaled_obs[:, idx].reshape(b, -1), (a[:, idx] / action_scale(world)).reshape(b, -1)],
            -1,
        )
        return jax.vmap(critic)(x)[:, 0]

    members = per_agent(critics, world.n_agents)
    return eqx.filter_vmap(one_critic, in_axes=(eqx.if_array(0), 1, 0), out_axes=1)(
        members, actions, order
    )
