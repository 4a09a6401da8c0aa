"""Training and evaluation throughput: env steps/s of the jitted training iteration (per
preset) and of batched evaluation episodes (unshielded and under MAMPS).

Usage: .venv/bin/python benchmarks/train_speed.py [--agents 3 --obstacles 3 --iters 20]
       .venv/bin/python benchmarks/train_speed.py --local [--iters 5] [--shapes 64x32,256x8]
       .venv/bin/python benchmarks/train_speed.py --profile [--backups brake,planned]
           [--shapes 64x32,256x8]

`--local` compares the trainers of docs/local_policy.md instead: the PPO trainer of the
shared local actor (the shipped `local` policy's configuration) and MADDPG's default preset
(shared networks, full observations), both collecting under MAMPS with the planned backup
in the world of 8 cars and 8 obstacles at the 4A4O density (arena half-width sqrt(8)/2),
and prints their ratio; then the shielded goal-policy episodes alone in that world, as many
worlds and steps as a PPO iteration collects (what any trainer under this shield can reach).
`--shapes` adds the PPO iteration at other rollout shapes (worlds x steps). An env step is
one step of one world, all its cars.

`--profile` times the parts of a PPO iteration (the collection without and under MAMPS,
the update) with the shipped actor, per backup and rollout shape (docs/local_policy.md).

The first line says which JAX CPU dispatch the timings ran under: synchronous (the default
of `mamps.configure_cpu()`) or asynchronous (`MAMPS_ASYNC_DISPATCH=1`, JAX's default).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from pathlib import Path

import equinox as eqx
import jax

import mamps
from mamps.baselines import goal_policy
from mamps.cars import CarWorld
from mamps.episode import episode_fn, episode_keys
from mamps.maddpg.config import preset
from mamps.maddpg.train import init_state, make_iteration
from mamps.shield import Shield


def measure(name: str, world: CarWorld, iters: int) -> None:
    cfg = preset(name, world.n_agents, warmup_steps=0)
    state, iteration = init_state(world, cfg), make_iteration(world, cfg)
    state, _ = iteration(state)  # compile
    jax.block_until_ready(state)
    t0 = time.perf_counter()
    for _ in range(iters):
        state, _ = iteration(state)
    jax.block_until_ready(state)
    dt = time.perf_counter() - t0
    print(
        f"{name:8s} {world.n_agents}A{world.n_obstacles}O: "
        f"{iters * cfg.steps_per_iter / dt:8.0f} env-steps/s "
        f"{iters * cfg.updates_per_iter / dt:7.1f} updates/s "
        f"(batch {cfg.batch_size}, {cfg.hidden_layers}x{cfg.hidden_width})"
    )


def timed(iteration, state, iters: int) -> tuple[float, object]:  # noqa: ANN001
    """Seconds of `iters` iterations after one compiling call, and the final state.

    The iterations start from fresh worlds: the first steps of their episodes, where a
    shield's checks are the cheapest (`--profile` covers whole episodes).
    """
    state, _ = iteration(state)
    jax.block_until_ready(state)
    t0 = time.perf_counter()
    for _ in range(iters):
        state, _ = iteration(state)
    jax.block_until_ready(state)
    return time.perf_counter() - t0, state


def measure_local(iters: int, shapes: list[tuple[int, int]]) -> None:
    """Env steps/s of PPO (the shipped `local` config) and MADDPG under MAMPS at 8A8O.

    `shapes` (worlds x steps) other than the shipped one time the same PPO config with
    another rollout shape (the same update per env step).
    """
    from mamps.ppo import PPOConfig
    from mamps.ppo import train as ppo_train

    base = CarWorld(
        n_agents=8, n_obstacles=8, arena_half_width=math.sqrt(8) / 2, backup_policy="planned"
    )
    shipped = Path(mamps.__file__).parent / "policies" / "local" / "config.json"
    ppo_cfg = PPOConfig(**json.loads(shipped.read_text())["train"])
    local = CarWorld(**{**base.__dict__, "observation": "local"})
    rates = []
    for n_envs, steps in [(ppo_cfg.n_envs, ppo_cfg.rollout_steps), *shapes]:
        c = dataclasses.replace(ppo_cfg, n_envs=n_envs, rollout_steps=steps)
        ppo_s, _ = timed(ppo_train.make_iteration(local, c), ppo_train.init_state(local, c), iters)
        rates.append((c, iters * c.steps_per_iter / ppo_s))
    cfg = preset("default", base.n_agents, warmup_steps=0, shield="mamps")
    maddpg_s, _ = timed(make_iteration(base, cfg), init_state(base, cfg), iters)
    maddpg_rate = iters * cfg.steps_per_iter / maddpg_s
    for c, rate in rates:
        print(
            f"ppo local 8A8O mamps (planned): {rate:8.0f} env-steps/s "
            f"({c.n_envs} worlds x {c.rollout_steps} steps, {c.epochs} epochs); "
            f"ratio ppo / maddpg: {rate / maddpg_rate:.1f}"
        )
    print(
        f"maddpg default 8A8O mamps (planned): {maddpg_rate:8.0f} env-steps/s "
        f"({cfg.n_envs} worlds x {cfg.rollout_steps} steps, {cfg.updates_per_iter} updates)"
    )
    # The ceiling of any trainer collecting under this shield: its episodes alone.
    measure_evaluation(dataclasses.replace(base, episode_steps=ppo_cfg.rollout_steps), "mamps",
                       ppo_cfg.n_envs, 3)  # fmt: skip


def profile_local(
    iters: int, backups: list[str], shapes: list[tuple[int, int]], first: bool = False
) -> None:
    """Seconds per env step of a PPO iteration's parts at 8A8O, with the shipped actor.

    For each backup and (worlds x steps): the collection without a shield (observe, actor,
    world step), the collection under MAMPS, and the update alone (GAE, epochs of
    minibatches) on the shielded collection's samples.
    """
    from mamps.ppo import PPOConfig
    from mamps.ppo import train as ppo_train
    from mamps.ppo.policy import load_net, shipped_local_path

    shipped = Path(mamps.__file__).parent / "policies" / "local" / "config.json"
    base_cfg = PPOConfig(**json.loads(shipped.read_text())["train"])
    net = load_net(shipped_local_path())[0]
    for backup in backups:
        world = CarWorld(
            n_agents=8, n_obstacles=8, arena_half_width=math.sqrt(8) / 2, backup_policy=backup,
            observation="local", episode_steps=424,
        )  # fmt: skip
        for n_envs, steps in shapes:
            cfg = dataclasses.replace(base_cfg, n_envs=n_envs, rollout_steps=steps)
            state = ppo_train.init_state(world, cfg)
            start = ppo_train.start_worlds(state)
            row = []
            # the worlds start and end together; `first`: one rollout from fresh worlds only
            calls = 1 if first else -(-world.episode_steps // steps)
            for shield in ("none", "mamps"):
                collect = eqx.filter_jit(
                    ppo_train.make_collect(world, dataclasses.replace(cfg, shield=shield))
                )
                s, _ = _best(_episode(collect, calls), (net, start, state.key), iters)
                row.append(s / calls)
            _, samples, _ = collect(net, start, state.key)
            last = jax.numpy.zeros(samples.value.shape[1:])
            update = eqx.filter_jit(ppo_train.make_update(cfg))
            u, _ = _best(update, (net, state.opt_state, samples, last, state.key), iters)
            n = cfg.steps_per_iter
            print(
                f"profile {backup:7s} {n_envs:4d} worlds x {steps:4d} steps: "
                f"collect unshielded {1e3 * row[0] / n:7.3f} ms/env-step, "
                f"under mamps {1e3 * row[1] / n:7.3f}, update {1e3 * u / n:7.3f}; "
                f"iteration ~{n / (row[1] + u):6.0f} env-steps/s"
            )


def _episode(collect, calls: int):  # noqa: ANN001, ANN202
    """`collect` chained `calls` times from the same worlds: a whole episode of the worlds,
    whose shield costs depend on the phase of the episode (all the worlds share it)."""

    def run(net, worlds, key):  # noqa: ANN001, ANN202
        for k in jax.random.split(key, calls):
            worlds, samples, _ = collect(net, worlds, k)
        return worlds, samples

    return run


def _best(fn, args: tuple, iters: int) -> tuple[float, object]:  # noqa: ANN001
    """Best wall seconds of `iters` calls `fn(*args)` after one compiling call, and the result."""
    out = jax.block_until_ready(fn(*args))
    best = float("inf")
    for _ in range(iters):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return best, out


def measure_evaluation(world: CarWorld, method: str, episodes: int, repeats: int) -> None:
    """Env steps/s of `episodes` batched episodes of the goal policy (compiled once)."""
    shield = None if method == "unshielded" else Shield(world, method)
    run = jax.jit(jax.vmap(episode_fn(world, goal_policy(world), shield, world.episode_steps)))
    keys = episode_keys(0, episodes)
    jax.block_until_ready(run(keys))  # compile
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(run(keys))
        best = min(best, time.perf_counter() - t0)
    print(
        f"evaluate {world.n_agents}A{world.n_obstacles}O {method:10s}: "
        f"{episodes * world.episode_steps / best:8.0f} env-steps/s "
        f"({episodes} episodes in {best:.2f} s, best of {repeats})"
    )


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--agents", type=int, default=3)
    parser.add_argument("--obstacles", type=int, default=3)
    parser.add_argument("--iters", type=int, default=20)
    parser.add_argument("--episodes", type=int, default=64, help="evaluation episodes")
    parser.add_argument("--repeats", type=int, default=3, help="timed evaluation runs")
    parser.add_argument("--local", action="store_true", help="PPO (local) against MADDPG")
    parser.add_argument("--profile", action="store_true", help="the PPO iteration's parts")
    parser.add_argument("--backups", default="brake,swerve,planned", help="for --profile")
    parser.add_argument(
        "--first-rollout", action="store_true", help="--profile: one rollout from fresh worlds"
    )
    parser.add_argument(
        "--shapes", default="64x32", help="worlds x steps for --profile (and more for --local)"
    )
    args = parser.parse_args()
    mamps.configure_cpu()
    dispatch = "async" if jax.config.values["jax_cpu_enable_async_dispatch"] else "synchronous"
    print(f"# JAX CPU dispatch: {dispatch}")
    if args.profile:
        shapes = [tuple(int(x) for x in s.split("x")) for s in args.shapes.split(",")]
        profile_local(args.iters, args.backups.split(","), shapes, args.first_rollout)  # type: ignore[arg-type]
        return
    if args.local:
        extra = [tuple(int(x) for x in s.split("x")) for s in args.shapes.split(",")]
        measure_local(args.iters, [s for s in extra if s != (64, 32)])  # type: ignore[misc]
        return
    world = CarWorld(n_agents=args.agents, n_obstacles=args.obstacles)
    for name in ("default", "paper"):
        measure(name, world, args.iters)
    for method in ("unshielded", "mamps"):
        measure_evaluation(world, method, args.episodes, args.repeats)


if __name__ == "__main__":
    main()
