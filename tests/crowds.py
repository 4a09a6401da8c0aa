"""Crowded car states drawn one way for the tests that compare two paths on them."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from mamps import CarState, CarWorld
from memories import steering_memory


def crowded_states(world: CarWorld, count: int, seed: int) -> tuple[CarState, jax.Array]:
    """Resets with speeds in [0, max_speed] (a quarter at rest), any headings, the world's
    steering memory where it keeps one, and wild proposals (uniform in [-1.5, 1.5])."""
    n = world.n_agents
    k1, k2, k3, k4, k5 = jax.random.split(jax.random.key(seed), 5)
    states = jax.vmap(world.reset)(jax.random.split(k1, count))
    speed = jax.random.uniform(k2, (count, n), maxval=world.max_speed)
    speed = jnp.where(jax.random.uniform(k3, (count, n)) < 0.25, 0.0, speed)
    heading = jax.random.uniform(k4, (count, n), minval=-np.pi, maxval=np.pi)
    agents = states.agents.at[..., 2].set(speed).at[..., 3].set(heading)
    states = with_agents(states, agents)
    memory = steering_memory(world, (count, n), seed)
    if memory is not None:
        states = eqx.tree_at(lambda s: s.steer, states, jnp.asarray(memory))
    proposed = jax.random.uniform(k5, (count, n, 2), minval=-1.5, maxval=1.5)
    return states, proposed


def with_agents(states: CarState, agents: jax.Array) -> CarState:
    """`states` with its agents' rows replaced."""
    return eqx.tree_at(lambda s: s.agents, states, agents)
