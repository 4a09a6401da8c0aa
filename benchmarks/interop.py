"""Env-steps/s of the interop envs (PettingZoo, JaxMARL), next to the raw shielded step.

Run: `.venv/bin/python benchmarks/interop.py [--seconds S] [--envs B]`.

PettingZoo: `mamps.pettingzoo_env(4, 4, shield=...)` stepped through `env.step` with dicts
of actions sampled uniformly over the action box (pre-drawn with NumPy, so the sampling is
not timed), resets included (every `episode_steps` = 300 steps). Its plain reference is the
raw jit-compiled `mamps.episode.shielded_step(world, shield, state, proposed)` called on its
own output state with the same actions from the same start states (so it visits the env's
states), one call and `block_until_ready` per step: what one
device call per step costs before any observation, reward, info or dict is made. Another
column times `env.action_space(agent).sample()` per agent inside the loop, as a user would.

JaxMARL: `mamps.interop.jaxmarl.jaxmarl_env(4, 4, shield=...)`, `--envs` worlds under
`jax.jit(jax.vmap(env.step))` in a `lax.scan` of one 300-step episode (actions sampled on
the device from the env's action spaces; JaxMARL's `step` also computes a reset every step).
Its reference is the same scan of vmapped raw `shielded_step` on arrays (no dicts,
observations, rewards, infos or resets).

Each env and its reference take turns (chunks of 200 PettingZoo steps, or one JaxMARL
episode) until each has run `--seconds`, after a warm-up (no compilation is timed), so a
change in the machine's other load falls on both alike. For PettingZoo the median time of
one step is printed too, which the scheduler's pauses on a loaded machine move much less
than the rates. The load average is printed: rates on a shared machine move with it.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import statistics
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import mamps
from mamps import CarWorld
from mamps.episode import shielded_step
from mamps.interop.jaxmarl import jaxmarl_env
from mamps.interop.pettingzoo import pettingzoo_env

N_AGENTS, N_OBSTACLES = 4, 4
SHIELDS: tuple[str | None, ...] = (None, "naive", "mamps")
POOL = 4096
"""Pre-drawn action dicts cycled through by the PettingZoo loops."""


@dataclasses.dataclass(frozen=True)
class Timing:
    """Throughput and per-step latency of one loop."""

    rate: float  # steps/s: the median over windows of steps / seconds
    median_us: float  # median of the per-step times


def measure(runs: dict[str, Callable[[], list[float]]], seconds: float) -> dict[str, Timing]:
    """Throughput and median per-step time of each loop, timed in alternation.

    Each `run()` takes some steps and returns their durations (one per step, or a batch's
    mean per step). The loops take turns for `seconds` each in all, so a change in the
    machine's other load falls on all of them alike. The median per-step time is also robust
    to the scheduler pausing the process on a loaded machine (the throughput is not).
    """
    for run in runs.values():
        run()  # warm-up (compilation)
    times: dict[str, list[float]] = {name: [] for name in runs}
    while min(sum(t) for t in times.values()) < seconds:
        for name, run in runs.items():
            times[name].extend(run())
    return {name: Timing(len(t) / sum(t), 1e6 * statistics.median(t)) for name, t in times.items()}


def uniform_actions(world: CarWorld, rng: np.random.Generator, shape: tuple[int, ...]) -> Any:
    high = np.array([world.max_accel, world.max_steer], np.float32)
    return rng.uniform(-high, high, (*shape, world.n_agents, 2)).astype(np.float32)


# --------------------------------------------------------------------------- PettingZoo


def pettingzoo_loop(shield: str | None, sample_in_loop: bool, chunk: int = 200) -> Callable:
    """`run()` stepping the env `chunk` times (resetting when the episode ends)."""
    env = pettingzoo_env(N_AGENTS, N_OBSTACLES, shield=shield, seed=0)
    rows = uniform_actions(env.world, np.random.default_rng(0), (POOL,))
    pool = [{a: rows[t, i] for i, a in enumerate(env.possible_agents)} for t in range(POOL)]
    for agent in env.possible_agents:
        env.action_space(agent).seed(0)
    env.reset(seed=0)
    t = 0

    def run() -> list[float]:
        nonlocal t
        times = []
        for _ in range(chunk):
            start = time.perf_counter()
            if not env.agents:
                env.reset()
            if sample_in_loop:
                actions = {a: env.action_space(a).sample() for a in env.agents}
            else:
                actions = pool[t % POOL]
            env.step(actions)
            times.append(time.perf_counter() - start)
            t += 1
        return times

    return run


def raw_step_loop(shield: str | None, chunk: int = 200) -> Callable:
    """`run()` calling the jitted `shielded_step` `chunk` times on its own output state."""
    world = CarWorld(n_agents=N_AGENTS, n_obstacles=N_OBSTACLES)
    guard = None
    if shield is not None:
        from mamps.shield import Shield

        guard = Shield(world, shield)
    step = jax.jit(lambda s, a: shielded_step(world, guard, s, a))
    reset = jax.jit(world.reset)
    actions = uniform_actions(world, np.random.default_rng(0), (POOL,))
    state, t, key = None, 0, jax.random.key(0)  # the env's key stream with seed 0

    def run() -> list[float]:
        nonlocal state, t, key
        times = []
        for _ in range(chunk):
            start = time.perf_counter()
            if t % world.episode_steps == 0:  # the env's episodes, step for step
                key, sub = jax.random.split(key)
                state = reset(sub)
            state, info = step(state, actions[t % POOL])
            jax.block_until_ready(info)
            times.append(time.perf_counter() - start)
            t += 1
        return times

    return run


# --------------------------------------------------------------------------- JaxMARL


def jaxmarl_loop(shield: str | None, envs: int) -> Callable:
    """`run()` scanning one episode of `envs` vmapped JaxMARL envs (one jitted program)."""
    env = jaxmarl_env(N_AGENTS, N_OBSTACLES, shield=shield)
    steps = env.world.episode_steps
    agents = env.agents

    def sample(key: jax.Array) -> dict[str, jax.Array]:
        keys = jax.random.split(key, len(agents))
        return {a: env.action_space(a).sample(k) for a, k in zip(agents, keys, strict=True)}

    @jax.jit
    def episode(key: jax.Array) -> jax.Array:
        key_reset, key_steps = jax.random.split(key)
        _, state = jax.vmap(env.reset)(jax.random.split(key_reset, envs))

        def body(state: Any, key: jax.Array) -> tuple[Any, jax.Array]:
            k_act, k_step = jax.random.split(key)
            actions = jax.vmap(sample)(jax.random.split(k_act, envs))
            _, state, rewards, _, _ = jax.vmap(env.step)(
                jax.random.split(k_step, envs), state, actions
            )
            return state, rewards[agents[0]].sum()

        return jax.lax.scan(body, state, jax.random.split(key_steps, steps))[1].sum()

    return _episodes(episode, envs * steps)


def raw_scan_loop(shield: str | None, envs: int) -> Callable:
    """`run()` scanning one episode of vmapped raw `shielded_step` on arrays."""
    world = CarWorld(n_agents=N_AGENTS, n_obstacles=N_OBSTACLES)
    guard = None
    if shield is not None:
        from mamps.shield import Shield

        guard = Shield(world, shield)
    high = jnp.array([world.max_accel, world.max_steer])

    @jax.jit
    def episode(key: jax.Array) -> jax.Array:
        key_reset, key_steps = jax.random.split(key)
        state = jax.vmap(world.reset)(jax.random.split(key_reset, envs))

        def body(state: Any, key: jax.Array) -> tuple[Any, jax.Array]:
            actions = jax.random.uniform(key, (envs, world.n_agents, 2), minval=-high, maxval=high)
            state, info = jax.vmap(lambda s, a: shielded_step(world, guard, s, a))(state, actions)
            return state, info.use_learned.sum()

        keys = jax.random.split(key_steps, world.episode_steps)
        final, kept = jax.lax.scan(body, state, keys)
        return kept.sum() + final.agents.sum()  # the steps are not dead code

    return _episodes(episode, envs * world.episode_steps)


def _episodes(episode: Callable[[jax.Array], jax.Array], steps: int) -> Callable:
    count = 0

    def run() -> list[float]:
        nonlocal count
        count += 1
        start = time.perf_counter()
        jax.block_until_ready(episode(jax.random.key(count)))
        return [(time.perf_counter() - start) / steps] * steps  # one batch: its mean per step

    return run


# --------------------------------------------------------------------------- report


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="time spent in each loop")
    parser.add_argument("--envs", type=int, default=64, help="vmapped JaxMARL worlds")
    args = parser.parse_args()
    mamps.configure_cpu()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"jax {jax.__version__} on {jax.devices()[0].platform}, {os.cpu_count()} CPUs, "
        f"{platform.processor() or platform.machine()}; load average {load:.1f} at start; "
        f"{N_AGENTS}A{N_OBSTACLES}O; {args.seconds:g} s in each loop, loops in alternation\n"
    )

    print("PettingZoo `env.step` (one device call and one transfer per step), batch 1:\n")
    print(
        "| shield | env.step (steps/s) | median step (us) | + action_space.sample() (steps/s) "
        "| raw shielded_step (steps/s) | median raw (us) | ratio | ratio of medians |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    mamps_line = ""
    for shield in SHIELDS:
        loops = {
            "env": pettingzoo_loop(shield, sample_in_loop=False),
            "sampled": pettingzoo_loop(shield, sample_in_loop=True),
            "raw": raw_step_loop(shield),
        }
        t = measure(loops, args.seconds)
        env, raw = t["env"], t["raw"]
        print(
            f"| {shield or 'none'} | {env.rate:,.0f} | {env.median_us:.0f} "
            f"| {t['sampled'].rate:,.0f} | {raw.rate:,.0f} | {raw.median_us:.0f} "
            f"| {env.rate / raw.rate:.2f} | {raw.median_us / env.median_us:.2f} |",
            flush=True,
        )
        if shield == "mamps":
            mamps_line = (
                f"shielded (MAMPS) env.step: {env.rate:,.0f}/s; "
                f"{1e6 / env.median_us:,.0f}/s at the median step time"
            )

    print(f"\nJaxMARL `jax.jit(jax.vmap(env.step))` in a scan, {args.envs} worlds:\n")
    print("| shield | env.step (env-steps/s) | raw shielded_step scan (env-steps/s) | ratio |")
    print("|---|---:|---:|---:|")
    for shield in SHIELDS:
        loops = {"env": jaxmarl_loop(shield, args.envs), "raw": raw_scan_loop(shield, args.envs)}
        t = measure(loops, args.seconds)
        ratio = t["env"].rate / t["raw"].rate
        print(
            f"| {shield or 'none'} | {t['env'].rate:,.0f} | {t['raw'].rate:,.0f} | {ratio:.2f} |",
            flush=True,
        )
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"\n{mamps_line}; load average {load:.1f} at the end.")


if __name__ == "__main__":
    main()
