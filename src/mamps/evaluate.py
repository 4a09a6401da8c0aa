"""Paired evaluation: policy + shield + world in one scanned, vmapped episode program.

Every method sees the same start states (the same reset keys) and the same policy randomness
(the same per-step keys), so differences between methods are the shield's doing. Episodes
produce per-episode rows; `summarize` turns rows into the paper's metrics with 95% intervals.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from mamps.baselines import SCRIPTED, Policy, observation_policy
from mamps.cars import CarState, CarWorld

METHODS = ("none", "naive", "mamps", "exact")
POLICIES = ("maddpg", "random", "adversarial", "nan", "goal")
LATENCY_SAMPLES = 200
"""Number of batch-1 shield decisions timed for the latency columns."""


class Episode(eqx.Module):
    """A batch of episodes (leading episode axis) or one episode: start and per-step records."""

    start: CarState  # the start state
    start_safe: Array  # (N,) bool: safe at the start
    start_reached: Array  # (N,) bool: at its goal at the start
    steps: StepRecord  # per-step records with a time axis


class StepRecord(eqx.Module):
    """What one shielded step did, per agent (a time axis is added by the scan)."""

    agents: Array  # (N, 4) state after the step: x, y, v, theta
    actions: Array  # (N, 2) actions handed to world.step (the shield's output)
    use_learned: Array  # (N,) bool: agent kept its proposed action
    safe: Array  # (N,) bool: safe over the whole step (swept closest approach)
    safe_sampled: Array  # (N,) bool: safe at the reached sample (the paper's check)
    reached: Array  # (N,) bool: at its goal after the step
    reward: Array  # (N,) reward of the step
    iterations: Array  # () int: recoverability checks the shield spent
    certified: Array  # () bool: the shield verified the action leads to a recoverable state


def policy_file(name: str) -> Path | None:
    """The checkpoint a policy name points to, or None for a named policy.

    A name ending in `.eqx` is a policy (or resumable) checkpoint; a folder is a training run,
    whose `best_policy.eqx` is used (else its `policy.eqx`).
    """
    if name in POLICIES:
        return None
    path = Path(name)
    if path.is_dir():
        for candidate in ("best_policy.eqx", "policy.eqx"):
            if (path / candidate).is_file():
                return path / candidate
        raise ValueError(f"policy={name!r} is a folder without best_policy.eqx or policy.eqx.")
    if name.endswith(".eqx"):
        if not path.is_file():
            raise ValueError(f"policy={name!r}: no such checkpoint file.")
        return path
    raise ValueError(
        f"policy={name!r} is unknown; choose one of {', '.join(POLICIES)}, or give a "
        "checkpoint (.eqx) or a training run folder."
    )


def make_policy(name: str, world: CarWorld) -> Policy:
    """A policy by name, scripted, shipped (`maddpg`) or from a checkpoint.

    `maddpg` is the shipped checkpoint for this setting; a checkpoint path or run folder (see
    `policy_file`) must have been trained in `world`.
    """
    from mamps.maddpg import load_policy, load_policy_file

    path = policy_file(name)
    if path is not None:
        return observation_policy(world, load_policy_file(path, world))
    if name == "maddpg":
        return observation_policy(world, load_policy(world.n_agents, world.n_obstacles))
    return SCRIPTED[name](world)


def make_shield(world: CarWorld, method: str, horizon: int | None = None) -> Any:
    """The shield for a method name (validated)."""
    if method not in METHODS:
        raise ValueError(f"method={method!r} is unknown; choose from {', '.join(METHODS)}.")
    from mamps.shield import Shield

    return Shield(world, method=method, horizon=horizon)


def episode_fn(world: CarWorld, policy: Policy, shield: Any, steps: int):
    """`run(key) -> Episode` for one episode of `steps` shielded steps.

    `shield=None` runs the policy without a shield and without any recoverability check
    (`iterations` 0, `certified` False); method "none" instead reports what a check would say.
    """
    judge = dataclasses.replace(world, safety="swept")

    def run(key: Array) -> Episode:
        key_reset, key_policy = jax.random.split(key)
        start = world.reset(key_reset)

        def body(state: CarState, t: Array) -> tuple[CarState, StepRecord]:
            proposed = policy(state, jax.random.fold_in(key_policy, t))
            if shield is None:
                actions = jnp.asarray(proposed, jnp.float32)
                use_learned = jnp.ones(world.n_agents, bool)
                iterations, certified = jnp.asarray(0), jnp.asarray(False)
            else:
                actions, info = shield(state, proposed)
                use_learned, iterations, certified = (
                    info.use_learned,
                    info.iterations,
                    info.certified,
                )
            nxt = world.step(state, actions)
            record = StepRecord(
                agents=nxt.agents,
                actions=actions,
                use_learned=use_learned,
                safe=judge.safe_step(state, nxt),
                safe_sampled=world.safe(nxt),
                reached=world.reached(nxt),
                reward=world.reward(state, actions, nxt),
                iterations=jnp.asarray(iterations, jnp.int32),
                certified=jnp.asarray(certified, bool),
            )
            return nxt, record

        _, records = jax.lax.scan(body, start, jnp.arange(steps))
        return Episode(
            start=start,
            start_safe=world.safe(start),
            start_reached=world.reached(start),
            steps=records,
        )

    return run


def episode_keys(seed: int, episodes: int) -> Array:
    """The reset and policy keys of `episodes` paired episodes (the same for every method)."""
    return jax.random.split(jax.random.key(seed), episodes)


def run_episodes(
    world: CarWorld, policy: Policy, shield: Any, keys: Array, steps: int | None = None
) -> Episode:
    """Run a batch of episodes as one jit-compiled program; results as NumPy arrays.

    With several devices the episodes are split across them with `shard_map`, each shard
    running its own loops. (Splitting two CPU cores into two JAX devices was measured slower
    than one device here: 6.1 s against 4.2 s for 128 4A4O MAMPS episodes, so the command
    keeps JAX's single CPU device.)
    """
    run = jax.vmap(episode_fn(world, policy, shield, steps or world.episode_steps))
    devices = jax.local_devices()
    count = keys.shape[0]
    if len(devices) > 1 and count >= len(devices):
        mesh = Mesh(np.asarray(devices), ("episodes",))
        run = jax.shard_map(
            run, mesh=mesh, in_specs=P("episodes"), out_specs=P("episodes"), check_vma=False
        )
        padded = -(-count // len(devices)) * len(devices)
        keys = jnp.concatenate([keys, keys[: padded - count]])
    episodes = jax.device_get(jax.jit(run)(keys))
    return jax.tree.map(lambda a: a[:count], episodes)


def episode_rows(episodes: Episode) -> list[dict[str, Any]]:
    """Per-episode rows (counts over agents and steps) from a batch of episodes."""
    records = episodes.steps
    safe = episodes.start_safe & records.safe.all(axis=1)
    safe_sampled = episodes.start_safe & records.safe_sampled.all(axis=1)
    reached = episodes.start_reached | records.reached.any(axis=1)
    rows = []
    for e in range(records.safe.shape[0]):
        rows.append(
            {
                "episode": e,
                "agents_safe": int(safe[e].sum()),
                "agents_safe_sampled": int(safe_sampled[e].sum()),
                "agents_reached": int(reached[e].sum()),
                "return": float(records.reward[e].sum()),
                "backup_steps": int((~records.use_learned[e]).sum()),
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
    ):
        hits = sum(r[column] for r in rows)
        out[name] = hits / trials
        out[name + "_ci"] = list(wilson_interval(hits, trials))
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
