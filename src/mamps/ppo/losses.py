"""PPO's pure losses (Schulman et al. 2017) and generalised advantage estimation."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array


def gae(
    rewards: Array, values: Array, dones: Array, last_value: Array, gamma: float, lam: float
) -> tuple[Array, Array]:
    """(advantages, returns) of a (T, ...) rollout (Schulman et al. 2016, eq. 16).

    delta_t = r_t + gamma V(s_{t+1}) (1 - d_t) - V(s_t), A_t = delta_t + gamma lambda
    (1 - d_t) A_{t+1}; `dones[t]` says the step t ended its episode (no bootstrap past it).
    """
    not_done = 1.0 - dones.astype(jnp.float32)
    next_values = jnp.concatenate([values[1:], last_value[None]], axis=0)
    deltas = rewards + gamma * next_values * not_done - values

    def back(carry: Array, x: tuple[Array, Array]) -> tuple[Array, Array]:
        delta, nd = x
        adv = delta + gamma * lam * nd * carry
        return adv, adv

    _, advantages = jax.lax.scan(back, jnp.zeros_like(last_value), (deltas, not_done), reverse=True)
    return advantages, advantages + values


def clipped_surrogate(log_prob: Array, old_log_prob: Array, advantages: Array, eps: float) -> Array:
    """-E[min(rho A, clip(rho, 1 - eps, 1 + eps) A)], rho = pi / pi_old (PPO, eq. 7).

    The advantages are normalised over the batch first.
    """
    adv = (advantages - jnp.mean(advantages)) / (jnp.std(advantages) + 1e-8)
    ratio = jnp.exp(log_prob - old_log_prob)
    clipped = jnp.clip(ratio, 1.0 - eps, 1.0 + eps)
    return -jnp.mean(jnp.minimum(ratio * adv, clipped * adv))


def value_loss(values: Array, returns: Array) -> Array:
    """1/2 E[(V(s) - R)^2] against the GAE returns."""
    return 0.5 * jnp.mean((values - returns) ** 2)


def gaussian_entropy(log_std: Array) -> Array:
    """Entropy of a diagonal Gaussian: sum(log sigma + 1/2 log(2 pi e))."""
    return jnp.sum(log_std + 0.5 * jnp.log(2 * jnp.pi * jnp.e))
