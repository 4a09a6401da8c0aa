"""Unshielded evaluation of a policy on held-out episodes (vmapped, scanned rollouts)."""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from mamps.cars import CarState, CarWorld
from mamps.maddpg.train import EVAL_STREAM

Policy = Callable[[Array], Array]
"""A joint policy: observations (N, obs_dim) -> actions (N, 2)."""


class EvalResult(eqx.Module):
    """Per-agent-episode outcomes of a batch of evaluation episodes."""

    reached: Array  # (K, N) bool: agent reached its goal at some step of episode k
    safe: Array  # (K, N) bool: agent was safe (world.safe) at every state of episode k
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


def rollout_outcomes(world: CarWorld, policy: Policy, key: Array) -> EvalResult:
    """One unshielded episode of `episode_steps` steps from `world.reset(key)` (unbatched)."""
    start = world.reset(key)

    def body(c: tuple[CarState, Array, Array, Array], _: None) -> tuple[tuple, None]:
        s, reached, safe, ret = c
        actions = policy(world.observe(s))
        nxt = world.step(s, actions)
        ret = ret + world.reward(s, actions, nxt)
        return (nxt, reached | world.reached(nxt), safe & world.safe(nxt), ret), None

    n = world.n_agents
    init = (start, world.reached(start), world.safe(start), jnp.zeros(n))
    (_, reached, safe, ret), _ = jax.lax.scan(body, init, None, length=world.episode_steps)
    return EvalResult(reached=reached, safe=safe, returns=ret)


def evaluate_policy(world: CarWorld, policy: Policy, keys: Array) -> EvalResult:
    """Outcomes of one episode per key, all episodes vmapped in one compiled program."""
    return eqx.filter_jit(jax.vmap(lambda k: rollout_outcomes(world, policy, k)))(keys)
