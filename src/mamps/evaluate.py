"""Paired evaluation: per-episode rows and the paper's metrics from episodes.

The episodes come from the one episode program (`mamps.episode`); every method sees the same
start states (the same reset keys) and the same policy randomness (the same per-step keys), so
differences between methods are the shield's doing. `episode_rows` turns episodes into rows
and `summarize` rows into the paper's metrics with 95% intervals, plus the liveness metrics
(`pr_stuck`, `mean_steps_to_goal`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from mamps.cars import CarState
from mamps.episode import Episode, outcomes

LATENCY_SAMPLES = 200
"""Number of batch-1 shield decisions timed for the latency columns."""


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
    """The paper's metrics over agent-episodes, each probability with a 95% Wilson interval."""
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
    out["mean_return"] = sum(r["return"] for r in rows) / len(rows)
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
