"""The trails of one shielded episode at scale, as a PNG.

Run from the repository root: `.venv/bin/python docs/scale/trails.py [--agents 256]
[--backup planned] [--seed 0] [--out docs/scale/trails_n256.png]`. N cars and N obstacles at
the paper's 4A4O density ([-w, w]^2, w = sqrt(N) / 2), the `goal` policy under MAMPS for
300 w steps (long enough for the unshielded policy to reach its goals). Each car's path is a
line from its start (a dot) towards its goal (a cross, filled where it was reached); the
obstacles are grey discs. Prints Pr(goal), Pr(stuck) and whether every car stayed safe.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import matplotlib
import numpy as np

import mamps
from mamps import CarWorld

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402


def main() -> None:
    """Run the episode, draw it, write the PNG."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--agents", type=int, default=256)
    parser.add_argument("--backup", default="planned")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("docs/scale/trails_n256.png"))
    parser.add_argument("--force", action="store_true", help="overwrite --out")
    args = parser.parse_args()
    if args.out.exists() and not args.force:
        raise SystemExit(f"{args.out} exists; pass --force to overwrite it.")
    mamps.configure_cpu()
    n = args.agents
    half = max(1.0, math.sqrt(n) / 2)
    steps = int(300 * half)
    world = CarWorld(
        n_agents=n,
        n_obstacles=n,
        arena_half_width=half,
        backup_policy=args.backup,
        episode_steps=steps,
    )
    run = mamps.evaluate_episodes(world, "goal", "mamps", episodes=1, seed=args.seed)
    m = run.metrics
    start, records = run.episodes.start, run.episodes.steps
    paths = np.concatenate([np.asarray(start.agents)[0][None], np.asarray(records.agents)[0]])
    reached = np.asarray(records.reached)[0].any(axis=0)
    safe = bool(np.asarray(records.safe).all())
    print(
        f"N={n} {args.backup}: Pr(goal) {m['pr_goal']:.3f}, Pr(stuck) {m['pr_stuck']:.3f}, "
        f"every car safe at every instant: {safe}"
    )

    fig, ax = plt.subplots(figsize=(8, 8))
    for z in np.asarray(start.obstacles)[0]:
        ax.add_patch(Circle(tuple(z), world.obstacle_radius, color="0.6", lw=0))
    colours = plt.cm.hsv(np.linspace(0, 1, n, endpoint=False))
    goals = np.asarray(start.goals)[0]
    for i in range(n):
        ax.plot(paths[:, i, 0], paths[:, i, 1], color=colours[i], lw=0.6)
        ax.plot(*paths[0, i, :2], "o", color=colours[i], ms=2)
        face = colours[i] if reached[i] else "none"
        ax.plot(*goals[i], "X", mec=colours[i], mfc=face, ms=4, mew=0.6)
    ax.set_xlim(-half, half)
    ax.set_ylim(-half, half)
    ax.set_aspect("equal")
    ax.set_title(
        f"{n} cars, {n} obstacles, MAMPS ({args.backup} backup), goal policy, {steps} steps:\n"
        f"{m['pr_goal']:.0%} of goals reached, no contact"
        if safe
        else f"{n} cars: contact"
    )
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
