"""Trails of one unicycle-swarm episode, unshielded and under MAMPS (docs/own_robots.md).

Run from the repository root: `.venv/bin/python docs/own_robots/trails.py [--seed 0]`. It
runs episode `seed` of `examples/unicycle_swarm.py` (16 robots, 8 rectangles, 4 x 4, 512
steps, the go-to-goal controller) with no shield and with MAMPS, and writes
docs/own_robots/trails.png: each robot's path from its start (circle) towards its goal
(cross), red where the step collided (continuous time), with Pr(safe) and Pr(goal) of the
episode in each panel's title.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "examples"))
import unicycle_swarm as us  # noqa: E402

import mamps  # noqa: E402


def corners(box: np.ndarray) -> np.ndarray:
    """(4, 2) corners of a rectangle (cx, cy, half-length, half-width, angle)."""
    c, s = np.cos(box[4]), np.sin(box[4])
    local = np.asarray([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * box[2:4]
    return box[:2] + local @ np.asarray([[c, s], [-s, c]])


def main() -> None:
    """Write the figure."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    mamps.configure_cpu()
    world = us.UnicycleSwarm()
    key = jax.random.split(jax.random.key(args.seed), 1)
    start = world.reset(jax.random.split(key[0])[0])
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.6))
    for ax, method in zip(axes, ("none", "mamps"), strict=True):
        out = jax.device_get(jax.jit(jax.vmap(us.episode(world, method, "goal", 512)))(key))
        trail, unsafe = out["trail"][0], out["unsafe"][0]
        for box in np.asarray(start.obstacles):
            ax.add_patch(Polygon(corners(box), color="0.45"))
        colours = plt.cm.tab20(np.linspace(0, 1, world.n_agents))
        for i in range(world.n_agents):
            ax.plot(trail[:, i, 0], trail[:, i, 1], color=colours[i], lw=1.2)
            ax.plot(*trail[0, i], "o", color=colours[i], ms=5)
            ax.plot(*np.asarray(start.goals[i]), "x", color=colours[i], ms=8, mew=2)
            if unsafe[i]:
                ax.plot(*trail[-1, i], "o", mfc="none", mec="red", ms=10, mew=2)
        ax.set(xlim=(0, world.area), ylim=(0, world.area), aspect="equal")
        name = "no shield" if method == "none" else "MAMPS"
        ax.set_title(
            f"{name}: Pr(safe) = {1 - unsafe.mean():.3f}, Pr(goal) = {out['reached'][0].mean():.3f}"
        )
    axes[0].text(
        0.02,
        0.02,
        "red ring (at its end): the robot collided on the way",
        transform=axes[0].transAxes,
    )
    fig.tight_layout()
    path = Path(__file__).with_name("trails.png")
    fig.savefig(path, dpi=110)
    print(f"wrote {path.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
