"""Training throughput of the MADDPG presets: env steps/s and updates/s of the jitted iteration.

Usage: .venv/bin/python benchmarks/train_speed.py [--agents 3 --obstacles 3 --iters 20]
"""

from __future__ import annotations

import argparse
import time

import jax

from mamps.cars import CarWorld
from mamps.maddpg.config import preset
from mamps.maddpg.train import init_state, make_iteration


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


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--agents", type=int, default=3)
    parser.add_argument("--obstacles", type=int, default=3)
    parser.add_argument("--iters", type=int, default=20)
    args = parser.parse_args()
    world = CarWorld(n_agents=args.agents, n_obstacles=args.obstacles)
    for name in ("default", "paper"):
        measure(name, world, args.iters)


if __name__ == "__main__":
    main()
