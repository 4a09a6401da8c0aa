"""A fixed-capacity replay buffer held as JAX arrays (a ring: new rows overwrite the oldest)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array


class Transitions(eqx.Module):
    """A batch of joint transitions; the leading axis indexes transitions."""

    obs: Array  # (B, N, obs_dim) float32: o_1..o_N before the step
    actions: Array  # (B, N, 2) float32: a_1..a_N taken
    rewards: Array  # (B, N) float32: r_1..r_N received
    next_obs: Array  # (B, N, obs_dim) float32: o'_1..o'_N after the step


class ReplayBuffer(eqx.Module):
    """Ring buffer of `capacity` joint transitions."""

    data: Transitions  # leaves with leading axis `capacity`
    position: Array  # () int32: next row to write
    size: Array  # () int32: rows holding data (<= capacity)

    @property
    def capacity(self) -> int:
        """Rows the buffer holds."""
        return int(self.data.rewards.shape[0])


def empty_buffer(capacity: int, n_agents: int, obs_dim: int, action_dim: int = 2) -> ReplayBuffer:
    """An empty buffer of `capacity` joint transitions."""
    z = jnp.zeros
    data = Transitions(
        obs=z((capacity, n_agents, obs_dim)),
        actions=z((capacity, n_agents, action_dim)),
        rewards=z((capacity, n_agents)),
        next_obs=z((capacity, n_agents, obs_dim)),
    )
    return ReplayBuffer(
        data=data, position=jnp.asarray(0, jnp.int32), size=jnp.asarray(0, jnp.int32)
    )


def push(buffer: ReplayBuffer, batch: Transitions) -> ReplayBuffer:
    """Append a batch (no larger than the capacity), wrapping around past the end."""
    k, cap = batch.rewards.shape[0], buffer.capacity
    rows = (buffer.position + jnp.arange(k)) % cap
    data = jax.tree.map(lambda d, b: d.at[rows].set(b), buffer.data, batch)
    return ReplayBuffer(
        data=data, position=(buffer.position + k) % cap, size=jnp.minimum(buffer.size + k, cap)
    )


def sample(buffer: ReplayBuffer, key: Array, batch_size: int) -> Transitions:
    """`batch_size` rows drawn uniformly with replacement from the filled part."""
    rows = jax.random.randint(key, (batch_size,), 0, jnp.maximum(buffer.size, 1))
    return jax.tree.map(lambda d: d[rows], buffer.data)
