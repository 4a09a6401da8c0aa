"""Held-out evaluation of a policy, optionally shielded (vmapped, scanned rollouts)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
from jax import Array

from mamps.baselines import observation_policy
from mamps.cars import CarWorld
from mamps.episode import Outcomes, episode_fn, outcomes
from mamps.maddpg.train import EVAL_STREAM

Policy = Callable[[Array], Array]
"""A joint policy: observations (N, obs_dim) -> actions (N, 2)."""
EvalResult = Outcomes
"""Per-agent-episode outcomes of a batch of evaluation episodes (`mamps.episode.Outcomes`)."""


def eval_keys(seed: int, episodes: int) -> Array:
    """Held-out episode keys: a stream that training never draws from."""
    return jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), EVAL_STREAM), episodes)


def rollout_outcomes(world: CarWorld, policy: Policy, key: Array, shield: Any = None) -> Outcomes:
    """One episode of `episode_steps` steps (unbatched), under `shield` (None: no shield).

    It runs the same episode program as `mamps evaluate` (`mamps.episode.episode_fn`). Safe
    means swept-safe at every step (no contact between samples either).
    """
    run = episode_fn(world, observation_policy(world, policy), shield, world.episode_steps)
    return outcomes(run(key))


def evaluate_policy(world: CarWorld, policy: Policy, keys: Array, shield: Any = None) -> Outcomes:
    """Outcomes of one episode per key, all episodes vmapped in one compiled program."""
    return eqx.filter_jit(jax.vmap(lambda k: rollout_outcomes(world, policy, k, shield)))(keys)
