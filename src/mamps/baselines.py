"""Hand-written policies for the car world: random, adversarial, broken (NaN) and go-to-goal.

Every policy here has the signature `policy(state, key) -> actions (N, 2)` and is pure and
jit-able, so that the evaluation can scan it. They exist to show that the shield serves any
policy, including hostile and broken ones.
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from mamps.cars import CarState, CarWorld
from mamps.episode import Actor, Policy

NAN_PROBABILITY = 0.1
"""Chance per step that the `nan` policy replaces one random agent's action by NaN."""


def _wrap(angle: Array) -> Array:
    return (angle + jnp.pi) % (2 * jnp.pi) - jnp.pi


def _steer_towards(world: CarWorld, state: CarState, targets: Array) -> Array:
    """Steering that turns each agent towards its target point (N, 2), saturated."""
    delta = targets - state.positions
    error = _wrap(jnp.arctan2(delta[:, 1], delta[:, 0]) - state.headings)
    return jnp.clip(2.0 * error, -world.max_steer, world.max_steer)


def random_policy(world: CarWorld) -> Policy:
    """Uniform random actions over the action box."""
    high = jnp.asarray([world.max_accel, world.max_steer], jnp.float32)

    def policy(state: CarState, key: Array) -> Array:
        del state
        return jax.random.uniform(key, (world.n_agents, 2), jnp.float32, -high, high)

    return policy


def adversarial_policy(world: CarWorld) -> Policy:
    """Full throttle, steering towards the nearest other agent (an obstacle with one agent)."""

    def policy(state: CarState, key: Array) -> Array:
        del key
        p = state.positions
        if world.n_agents > 1:
            d = jnp.sum((p[:, None] - p[None]) ** 2, axis=-1)
            d = jnp.where(jnp.eye(world.n_agents, dtype=bool), jnp.inf, d)
            targets = p[jnp.argmin(d, axis=1)]
        else:
            targets = jnp.broadcast_to(state.obstacles[0], p.shape) if world.n_obstacles else p
        accel = jnp.full((world.n_agents,), world.max_accel, jnp.float32)
        return jnp.stack([accel, _steer_towards(world, state, targets)], axis=-1)

    return policy


def goal_policy(world: CarWorld) -> Policy:
    """Drive at the goal with a speed that lets the car stop on it; ignores everyone else."""

    def policy(state: CarState, key: Array) -> Array:
        del key
        dist = jnp.linalg.norm(state.goals - state.positions, axis=-1)
        target_speed = jnp.minimum(0.8 * jnp.sqrt(2 * world.max_accel * dist), world.max_speed)
        accel = jnp.clip(5.0 * (target_speed - state.speeds), -world.max_accel, world.max_accel)
        return jnp.stack([accel, _steer_towards(world, state, state.goals)], axis=-1)

    return policy


def nan_policy(world: CarWorld) -> Policy:
    """The go-to-goal policy, but on random steps one random agent emits NaN (a broken net)."""
    base = goal_policy(world)

    def policy(state: CarState, key: Array) -> Array:
        k_when, k_who = jax.random.split(key)
        broken = jax.random.bernoulli(k_when, NAN_PROBABILITY)
        who = jax.random.randint(k_who, (), 0, world.n_agents)
        hit = broken & (jnp.arange(world.n_agents) == who)
        return jnp.where(hit[:, None], jnp.nan, base(state, key))

    return policy


class ObservationPolicy(eqx.Module):
    """A `Policy` that acts on the world's observations: `actor(world.observe(state))`.

    A Module, so that an actor holding arrays (a network's weights) is traced by the episode
    program rather than baked into it: new weights reuse the compiled program.
    """

    world: CarWorld = eqx.field(static=True)
    actor: Actor  # observations (N, obs_dim) -> actions (N, 2)

    def __call__(self, state: CarState, key: Array) -> Array:
        """The actor's actions on this state's observations (the key is unused)."""
        del key
        return self.actor(self.world.observe(state))


def observation_policy(world: CarWorld, actor: Actor) -> Policy:
    """Adapt a decentralised learned actor `observations (N, obs_dim) -> actions` to a Policy."""
    return ObservationPolicy(world, actor)


SCRIPTED: dict[str, Callable[[CarWorld], Policy]] = {
    "random": random_policy,
    "adversarial": adversarial_policy,
    "nan": nan_policy,
    "goal": goal_policy,
}
