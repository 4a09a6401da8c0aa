"""Held-out evaluation of a policy, optionally shielded (vmapped, scanned rollouts)."""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
from jax import Array

from mamps.baselines import observation_policy
from mamps.cars import CarWorld
from mamps.disturbances import Disturb
from mamps.episode import Actor, Outcomes, episode_fn, outcomes
from mamps.maddpg.train import EVAL_STREAM

EvalResult = Outcomes
"""Per-agent-episode outcomes of a batch of evaluation episodes (`mamps.episode.Outcomes`)."""


def eval_keys(seed: int, episodes: int) -> Array:
    """Held-out episode keys: a stream that training never draws from."""
    return jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), EVAL_STREAM), episodes)


def rollout_outcomes(
    world: CarWorld, policy: Actor, key: Array, shield: Any = None, disturb: Disturb | None = None
) -> Outcomes:
    """One episode of `episode_steps` steps (unbatched), under `shield` (None: no shield).

    It runs the same episode program as `mamps evaluate` (`mamps.episode.episode_fn`), with
    the slips `disturb` draws (`mamps.disturbances`; needed, and only allowed, where the world
    is disturbed). Safe means swept-safe at every step (no contact between samples either).
    """
    _check_disturb(world, disturb)
    run = episode_fn(world, observation_policy(world, policy), shield, world.episode_steps, disturb)
    return outcomes(run(key))


def evaluate_policy(
    world: CarWorld, policy: Actor, keys: Array, shield: Any = None, disturb: Disturb | None = None
) -> Outcomes:
    """Outcomes of one episode per key, all episodes vmapped in one compiled program."""
    return eqx.filter_jit(jax.vmap(lambda k: rollout_outcomes(world, policy, k, shield, disturb)))(
        keys
    )


def _check_disturb(world: CarWorld, disturb: Disturb | None) -> None:
    """Refuse a disturbed world without slips, and slips in an exact world.

    A disturbed world's step without slips predicts (its `slip` grows), it does not simulate.
    """
    if (world.disturbance > 0) != (disturb is not None):
        raise ValueError(
            f"this world's disturbance is {world.disturbance}: pass disturb= (the slips, "
            "`mamps.disturbances.make_disturbance(world, mode)`) exactly when it is > 0."
        )
