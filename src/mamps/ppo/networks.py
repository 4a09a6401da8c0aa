"""The shared actor-critic: deep sets over each car's neighbour slots (equinox).

A car's local observation (`mamps.cars.task.observe_local`) is its own features, K car
slots and K obstacle slots, each slot with a mask. Each kind of slot goes through one MLP
(a linear layer and a ReLU, the same for every slot), and a masked max over the slots
pools them: the output does not
depend on the order of the slots, nor on K. A head MLP maps the own features and the two
pooled vectors to the action mean (actor) or the value (critic).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from mamps.cars import CarWorld
from mamps.cars.task import CAR_SLOT, OBSTACLE_SLOT, OWN_FEATURES


def split_local(obs: Array) -> tuple[Array, Array, Array]:
    """(own (6,), cars (K, 5), obstacles (K, 3)) of one car's local observation (D,)."""
    k = (obs.shape[-1] - OWN_FEATURES) // (CAR_SLOT + OBSTACLE_SLOT)
    cars_end = OWN_FEATURES + k * CAR_SLOT
    return (
        obs[:OWN_FEATURES],
        obs[OWN_FEATURES:cars_end].reshape(k, CAR_SLOT),
        obs[cars_end:].reshape(k, OBSTACLE_SLOT),
    )


class SetEncoder(eqx.Module):
    """Per-slot linear layer and ReLU (so >= 0), and a max over the unmasked slots (0 if none)."""

    mlp: eqx.nn.MLP

    def __init__(self, features: int, width: int, key: Array) -> None:
        """An encoder of slots with `features` values, the last of which is the mask."""
        self.mlp = eqx.nn.MLP(features - 1, width, width, 0, final_activation=jax.nn.relu, key=key)

    def __call__(self, slots: Array) -> Array:
        """(width,) pooled features of `slots` (K, features)."""
        h = jax.vmap(self.mlp)(slots[:, :-1])
        return jnp.max(jnp.where(slots[:, -1:] > 0, h, 0.0), axis=0)


class LocalNet(eqx.Module):
    """One car's local observation -> `out` values, invariant to the order of its slots."""

    cars: SetEncoder
    obstacles: SetEncoder
    head: eqx.nn.MLP

    def __init__(self, out: int, width: int, key: Array) -> None:
        """A network with `out` outputs and hidden layers of `width` units."""
        k_cars, k_obs, k_head = jax.random.split(key, 3)
        self.cars = SetEncoder(CAR_SLOT, width, k_cars)
        self.obstacles = SetEncoder(OBSTACLE_SLOT, width, k_obs)
        self.head = eqx.nn.MLP(
            OWN_FEATURES + 2 * width, out, 2 * width, 2, activation=jax.nn.tanh, key=k_head
        )

    def __call__(self, obs: Array) -> Array:
        """(out,) for one car's observation (D,)."""
        own, cars, obstacles = split_local(obs)
        return self.head(jnp.concatenate([own, self.cars(cars), self.obstacles(obstacles)]))


class ActorCritic(eqx.Module):
    """The shared Gaussian actor (tanh mean, learned log std) and its value network."""

    actor: LocalNet
    critic: LocalNet
    log_std: Array  # (2,) log std of the actions, in units of the action limits
    limits: tuple[float, float] = eqx.field(static=True)  # (max_accel, max_steer)

    def __init__(self, world: CarWorld, width: int, log_std_init: float, key: Array) -> None:
        """Fresh weights for `world`'s action limits."""
        k_actor, k_critic = jax.random.split(key)
        self.actor = LocalNet(2, width, k_actor)
        self.critic = LocalNet(1, width, k_critic)
        self.log_std = jnp.full((2,), log_std_init, jnp.float32)
        self.limits = (float(world.max_accel), float(world.max_steer))

    def mean(self, obs: Array) -> Array:
        """(2,) action mean in units of the limits, in [-1, 1], for one car."""
        return jnp.tanh(self.actor(obs))

    def value(self, obs: Array) -> Array:
        """() value estimate for one car."""
        return self.critic(obs)[0]

    def to_actions(self, unit: Array) -> Array:
        """Actions (..., 2) [accel, steer] from values in units of the limits."""
        return unit * jnp.asarray(self.limits, jnp.float32)

    def act(self, observations: Array) -> Array:
        """Deterministic actions (N, 2) of every car: the scaled means."""
        return self.to_actions(jax.vmap(self.mean)(observations))


def gaussian_log_prob(x: Array, mean: Array, log_std: Array) -> Array:
    """The log density of N(mean, exp(log_std)^2) at x, summed over the last axis."""
    z = (x - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z * z - log_std - 0.5 * jnp.log(2 * jnp.pi), axis=-1)
