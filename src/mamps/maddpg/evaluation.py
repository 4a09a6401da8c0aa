"""Held-out evaluation of a policy, optionally shielded (vmapped, scanned rollouts)."""

from __future__ import annotations

from typing import Any

import jax
from jax import Array

from mamps.baselines import observation_policy
from mamps.cars import CarWorld
from mamps.disturbances import Disturb
from mamps.episode import Actor, Outcomes, outcomes, run_episodes
from mamps.evaluate import check_disturbance
from mamps.maddpg.train import EVAL_STREAM


def eval_keys(seed: int, episodes: int) -> Array:
    """Held-out episode keys: a stream that training never draws from."""
    return jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), EVAL_STREAM), episodes)


def evaluate_policy(
    world: CarWorld, policy: Actor, keys: Array, shield: Any = None, disturb: Disturb | None = None
) -> Outcomes:
    """Per-agent outcomes of one `episode_steps`-step episode per key, under `shield`.

    The episodes are those of `mamps evaluate` (`mamps.episode.run_episodes`, the one
    episode program), with the slips `disturb` draws (`mamps.disturbances`; needed, and only
    allowed, where the world is disturbed). Safe means swept-safe at every step (no contact
    between samples either). An actor that is a pytree of its weights (`eqx.Partial(act,
    actors, world)`) reuses the compiled program for new weights.
    """
    check_disturbance(world, disturb)
    episodes = run_episodes(world, observation_policy(world, policy), shield, keys, None, disturb)
    return outcomes(episodes)
