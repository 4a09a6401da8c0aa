"""Unshielded evaluation of a policy on held-out episodes (vmapped, scanned rollouts)."""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from mamps.baselines import observation_policy
from mamps.cars import CarWorld
from mamps.evaluate import Episode, episode_fn
from mamps.maddpg.train import EVAL_STREAM

Policy = Callable[[Array], Array]
"""A joint policy: observations (N, obs_dim) -> actions (N, 2)."""


class EvalResult(eqx.Module):
    """Per-agent-episode outcomes of a batch of evaluation episodes."""

    reached: Array  # (K, N) bool: agent reached its goal at some step of episode k
    safe: Array  # (K, N) bool: agent was safe at the start and on every (swept) step of episode k
    returns: Array  # (K, N) float32: undiscounted return of agent in episode k

    @property
    def pr_goal(self) -> float:
        """Fraction of (episode, agent) pairs that reached the goal."""
        return float(jnp.mean(self.reached))

    @property
    def pr_safe(self) -> float:
        """Fraction of (episode, agent) pairs never unsafe."""
        return float(jnp.mean(self.safe))

    @property
    def mean_return(self) -> float:
        """Mean over episodes and agents of the undiscounted return."""
        return float(jnp.mean(self.returns))


def eval_keys(seed: int, episodes: int) -> Array:
    """Held-out episode keys: a stream that training never draws from."""
    return jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), EVAL_STREAM), episodes)


def outcomes(episodes: Episode) -> EvalResult:
    """Per-agent outcomes of one episode or a batch of them (`mamps.evaluate.Episode`)."""
    steps = episodes.steps
    return EvalResult(
        reached=episodes.start_reached | jnp.any(steps.reached, axis=-2),
        safe=episodes.start_safe & jnp.all(steps.safe, axis=-2),
        returns=jnp.sum(steps.reward, axis=-2),
    )


def rollout_outcomes(world: CarWorld, policy: Policy, key: Array) -> EvalResult:
    """One unshielded episode of `episode_steps` steps (unbatched).

    It runs the same episode program as `mamps evaluate` (`mamps.evaluate.episode_fn` with no
    shield and no checks). Safe means swept-safe at every step (no contact between samples either).
    """
    run = episode_fn(world, observation_policy(world, policy), None, world.episode_steps)
    return outcomes(run(key))


def evaluate_policy(world: CarWorld, policy: Policy, keys: Array) -> EvalResult:
    """Outcomes of one episode per key, all episodes vmapped in one compiled program."""
    return eqx.filter_jit(jax.vmap(lambda k: rollout_outcomes(world, policy, k)))(keys)
