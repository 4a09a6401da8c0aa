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


def init_actors(key: Array, world: CarWorld, cfg: TrainConfig) -> eqx.nn.MLP:
    """N stacked actors o_i -> pre-tanh action (leaves have a leading axis of size N)."""
    keys = jax.random.split(key, world.n_agents)
    return eqx.filter_vmap(lambda k: _mlp(k, world.obs_dim, world.action_dim, cfg))(keys)


def init_critics(key: Array, world: CarWorld, cfg: TrainConfig) -> eqx.nn.MLP:
    """N stacked centralised critics Q_i(o_1..o_N, a_1..a_N) -> scalar."""
    keys = jax.random.split(key, world.n_agents)
    joint = world.n_agents * (world.obs_dim + world.action_dim)
    return eqx.filter_vmap(lambda k: _mlp(k, joint, 1, cfg))(keys)


def act(actors: eqx.nn.MLP, world: CarWorld, obs: Array) -> Array:
    """Deterministic actions mu_i(o_i) for one joint observation: (N, obs_dim) -> (N, 2)."""
    raw = eqx.filter_vmap(lambda m, o: m(o))(actors, obs / obs_scale(world))
    return jnp.tanh(raw) * action_scale(world)


def act_batch(actors: eqx.nn.MLP, world: CarWorld, obs: Array) -> Array:
    """`act` over a leading batch axis: (B, N, obs_dim) -> (B, N, 2)."""
    return jax.vmap(lambda o: act(actors, world, o))(obs)


def q_values(critics: eqx.nn.MLP, world: CarWorld, obs: Array, actions: Array) -> Array:
    """Every agent's Q_i of a batch of joint observations and actions: -> (B, N)."""
    x = jnp.concatenate(
        [
            (obs / obs_scale(world)).reshape(obs.shape[0], -1),
            (actions / action_scale(world)).reshape(actions.shape[0], -1),
        ],
        axis=-1,
    )

    def one_critic(critic: eqx.nn.MLP) -> Array:
        return jax.vmap(critic)(x)[:, 0]

    return eqx.filter_vmap(one_critic, out_axes=1)(critics)


def q_values_per_agent(critics: eqx.nn.MLP, world: CarWorld, obs: Array, actions: Array) -> Array:
    """Q_i(x, a^(i)) where critic i sees its own joint actions a^(i): actions (B, N, N, 2)."""
    flat_obs = (obs / obs_scale(world)).reshape(obs.shape[0], -1)

    def one_critic(critic: eqx.nn.MLP, a: Array) -> Array:
        x = jnp.concatenate([flat_obs, (a / action_scale(world)).reshape(a.shape[0], -1)], -1)
        return jax.vmap(critic)(x)[:, 0]

    return eqx.filter_vmap(one_critic, in_axes=(eqx.if_array(0), 1), out_axes=1)(critics, actions)
