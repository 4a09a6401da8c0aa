"""Paired evaluation: run and score episodes, per-episode rows, the paper's metrics.

`evaluate_episodes` is the one public way to run and score a batch of episodes: the `mamps`
command and the experiments call it. The episodes come from the one episode program
(`mamps.episode`); every policy and shield given the same seed sees the same start states
(the same reset keys) and the same policy randomness (the same per-step keys), so
differences between methods are the shield's doing. `episode_rows` turns episodes into rows
and `summarize` rows into the paper's metrics with 95% intervals, plus the liveness metrics
(`pr_stuck`, `mean_steps_to_goal`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from mamps.cars import CarState, CarWorld
from mamps.disturbances import Disturb
from mamps.episode import Episode, Policy, episode_keys, outcomes, run_episodes

LATENCY_SAMPLES = 200
"""Number of batch-1 shield decisions timed for the latency columns."""


class Evaluation(NamedTuple):
    """A scored batch of paired episodes."""

    metrics: dict[str, Any]  # `summarize` of the rows: probabilities with 95% intervals
    rows: list[dict[str, Any]]  # one per episode (`episode_rows`)
    episodes: Episode  # every step's record, NumPy arrays with a leading episode axis


def evaluate_episodes(
    world: CarWorld,
    policy: Policy | str,
    shield: Any = "mamps",
    *,
    episodes: int = 100,
    seed: int = 0,
    steps: int | None = None,
    disturb: Disturb | None = None,
    keys: Array | None = None,
) -> Evaluation:
    """Run `episodes` paired episodes of `world` under `policy` and `shield`, and score them.

    Args:
        world: the world stepped (and simulated, when `shield` is a method name).
        policy: `policy(state, key) -> actions (N, 2)`, or a name: "maddpg",
            "maddpg-shielded", "goal", "random", "adversarial", "nan", a checkpoint (.eqx)
            or a training run folder (`mamps.named.make_policy`).
        shield: a `mamps.Shield` (it may simulate another world than `world`) or another
            filter (`mamps.filters`), a method name ("none", "naive", "mamps", "exact",
            "cbf", "cbf-dec", "orca"), or None: no shield and no check.
        episodes: number of episodes; their keys are `episode_keys(seed, episodes)`.
        seed: the seed of the episode keys: the same seed, the same start states and policy
            randomness for every policy and shield.
        steps: steps per episode (default `world.episode_steps`).
        disturb: the slips of a disturbed world (`mamps.disturbances.make_disturbance`).
        keys: the episode keys themselves, instead of `episodes` and `seed`.

    The compiled program is reused by later calls with the same world, policy, shield,
    steps and disturbance (named policies and shields included).
    """
    from mamps.filters import make_filter
    from mamps.named import cached_policy

    if keys is None:
        _check_count("episodes", episodes)
        keys = episode_keys(seed, episodes)
    if steps is not None:
        _check_count("steps", steps)
    check_disturbance(world, disturb)
    if isinstance(shield, str):
        shield = make_filter(world, shield)
    if isinstance(policy, str):
        policy = cached_policy(policy, world)
    run = run_episodes(world, policy, shield, keys, steps, disturb)
    rows = episode_rows(run)
    return Evaluation(metrics=summarize(rows), rows=rows, episodes=run)


def check_disturbance(world: CarWorld, disturb: Disturb | None) -> None:
    """Refuse a disturbed world without slips, and slips in an exact world.

    A disturbed world's step without slips predicts (its `slip` grows), it does not simulate.
    """
    if (world.disturbance > 0) != (disturb is not None):
        raise ValueError(
            f"this world's disturbance is {world.disturbance}: pass disturb= (the slips, "
            "`mamps.disturbances.make_disturbance(world, mode)`) exactly when it is > 0."
        )


def _check_count(name: str, value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name}={value!r} is invalid: it must be an integer >= 1.")


def episode_rows(episodes: Episode) -> list[dict[str, Any]]:
    """Per-episode rows (counts over agents and steps) from a batch of episodes."""
    records = episodes.steps
    out = jax.device_get(outcomes(episodes))
    to_goal = np.where(out.steps_to_goal >= 0, out.steps_to_goal, 0)
    rows = []
    for e in range(records.safe.shape[0]):
        rows.append(
            {
                "episode": e,
                "agents_safe": int(out.safe[e].sum()),
                "agents_safe_sampled": int(out.safe_sampled[e].sum()),
                "agents_reached": int(out.reached[e].sum()),
                "agents_stuck": int(out.stuck[e].sum()),
                "steps_to_goal_sum": int(to_goal[e].sum()),
                "return": float(records.reward[e].sum()),
                "backup_steps": int(out.backup_steps[e].sum()),
                "iterations": int(records.iterations[e].sum()),
                "certified_steps": int(records.certified[e].sum()),
                "steps": int(records.safe.shape[1]),
                "n_agents": int(records.safe.shape[2]),
            }
        )
    return rows


def summarize(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The paper's metrics over agent-episodes, each probability with a 95% Wilson interval.

    `mean_return` is the mean undiscounted return of an agent-episode (as
    `mamps.episode.Outcomes.mean_return` and the trainer's `eval_return`).
    """
    if not rows:
        raise ValueError("summarize needs at least one episode row.")
    n_agents = rows[0]["n_agents"]
    trials = n_agents * len(rows)
    agent_steps = sum(r["steps"] for r in rows) * n_agents
    steps = sum(r["steps"] for r in rows)
    out: dict[str, Any] = {"episodes": len(rows)}
    for name, column in (
        ("pr_safe", "agents_safe"),
        ("pr_safe_sampled", "agents_safe_sampled"),
        ("pr_goal", "agents_reached"),
        ("pr_stuck", "agents_stuck"),
    ):
        hits = sum(r[column] for r in rows)
        out[name] = hits / trials
        out[name + "_ci"] = list(wilson_interval(hits, trials))
    reached = sum(r["agents_reached"] for r in rows)
    out["mean_steps_to_goal"] = (
        sum(r["steps_to_goal_sum"] for r in rows) / reached if reached else math.nan
    )
    out["mean_return"] = sum(r["return"] for r in rows) / trials  # per agent-episode
    out["backup_fraction"] = sum(r["backup_steps"] for r in rows) / agent_steps
    out["mean_iterations"] = sum(r["iterations"] for r in rows) / steps
    out["certified_fraction"] = sum(r["certified_steps"] for r in rows) / steps
    return out


def wilson_interval(hits: int, trials: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval for a binomial proportion."""
    if trials <= 0:
        raise ValueError(f"trials={trials} must be positive.")
    p = hits / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def decision_latency(
    shield: Any, states: CarState, proposed: Array, calls: int | None = None
) -> tuple[float, float]:
    """Median and p99 (microseconds) of jit-compiled batch-1 shield decisions on given states.

    `states` and `proposed` carry a leading sample axis. Each timed call decides one sample
    (`jax.jit(shield)`, then `block_until_ready`), cycling through the samples for `calls`
    calls (default: one per sample), after a warm-up on up to 50 of them.
    """
    decide = jax.jit(shield)
    count = proposed.shape[0]
    samples = [
        jax.block_until_ready(jax.tree.map(lambda a, i=i: jnp.asarray(a[i]), (states, proposed)))
        for i in range(count)
    ]
    for sample in samples[:50]:
        jax.block_until_ready(decide(*sample))
    calls = count if calls is None else calls
    us = np.empty(calls)
    for k in range(calls):
        sample = samples[k % count]
        t0 = time.perf_counter()
        jax.block_until_ready(decide(*sample))
        us[k] = (time.perf_counter() - t0) * 1e6
    return float(np.median(us)), float(np.percentile(us, 99))
