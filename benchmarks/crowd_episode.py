"""Shielded episode time in a fast crowd: the local policy at 256 cars under the planned backup.

Run: `.venv/bin/python benchmarks/crowd_episode.py [--agents 256] [--steps 600] [--divisor 8]`.

One episode (seed 0) of the shipped `local` policy under MAMPS with the planned backup and its
broad phase, N cars and N obstacles at the 4A4O density: the local policy drives faster than
the goal policy, so many of its cars' braking boxes are too tall for the sweep's strips and
take one of the broad phase's `wide_capacity` dense rows; where they do not fit, the shield
runs its dense rollout. `--divisor D` sets that bound to max(16, (N + M) / D) for this run
(the library's is 8), the reference to compare it with; the episode's digest (the sum of
|x, y, v, theta| over every step) shows that the decisions are the same. Prints the time of
the second call (the first compiles) and ms per step.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

import mamps
from mamps.cars import broad_phase
from mamps.episode import episode_keys, run_episodes
from mamps.named import cached_policy
from mamps.ppo.policy import load_net, shipped_local_path
from mamps.shield import Shield


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--agents", type=int, default=256)
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--divisor", type=int, default=None, help="wide rows: one per D boxes")
    args = parser.parse_args()
    mamps.configure_cpu()
    if args.divisor is not None:
        d = args.divisor
        broad_phase.wide_capacity = lambda w: max(16, (w.n_agents + w.n_obstacles) // d)
    n = args.agents
    world = dataclasses.replace(
        load_net(shipped_local_path())[1],
        n_agents=n,
        n_obstacles=n,
        arena_half_width=max(1.0, (n**0.5) / 2),
        episode_steps=args.steps,
    )
    policy, shield, keys = cached_policy("local", world), Shield(world, "mamps"), episode_keys(0, 1)
    run_episodes(world, policy, shield, keys)  # compiles
    t0 = time.perf_counter()
    episode = run_episodes(world, policy, shield, keys)
    took = time.perf_counter() - t0
    digest = float(np.abs(episode.steps.agents).sum())
    print(
        f"N={n}, {args.steps} steps, wide rows {broad_phase.wide_capacity(world)}: {took:.1f} s "
        f"({1e3 * took / args.steps:.1f} ms a step); digest {digest:.4f}"
    )


if __name__ == "__main__":
    main()
