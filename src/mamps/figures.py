"""The paper's figures: Fig. 2 (naive vs MAMPS), Fig. 3 (training curves), Fig. 4 (results)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mamps.cars import CarState, CarWorld  # noqa: E402
from mamps.evaluate import Episode  # noqa: E402

METHOD_LABELS = {
    "none": "MADDPG",
    "naive": "MADDPG+Naive",
    "mamps": "MADDPG+MAMPS",
    "exact": "MADDPG+Exact",
}


def fig4(rows: Sequence[dict[str, Any]], path: Path) -> Path:
    """Pr(safe) and Pr(reach goal) per setting and method, with 95% intervals."""
    settings = list(dict.fromkeys(f"{r['agents']}A{r['obstacles']}O" for r in rows))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    width = 0.8 / len(methods)
    x = np.arange(len(settings))
    for ax, metric, label in (
        (axes[0], "pr_safe", "Pr(safe)"),
        (axes[1], "pr_goal", "Pr(reach goal)"),
    ):
        for k, method in enumerate(methods):
            by = {f"{r['agents']}A{r['obstacles']}O": r for r in rows if r["method"] == method}
            vals = np.array([by[s][metric] for s in settings])
            ci = np.array([by[s][metric + "_ci"] for s in settings])
            err = np.stack([vals - ci[:, 0], ci[:, 1] - vals])
            ax.bar(
                x + (k - (len(methods) - 1) / 2) * width,
                vals,
                width,
                yerr=err,
                capsize=2,
                label=METHOD_LABELS.get(method, method),
            )
        ax.set_xticks(x, settings)
        ax.set_ylim(0, 1.05)
        ax.set_ylabel(label)
        ax.grid(axis="y", alpha=0.3)
    axes[1].legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def episode_gif_from_run(
    world: CarWorld,
    run: Episode,
    episode: int,
    path: Path,
    title: str | None = None,
    every: int = 2,
) -> Path:
    """Animate one episode of a batch, agents on the backup highlighted."""
    from mamps.render import episode_gif

    agents = np.concatenate([run.start.agents[episode][None], run.steps.agents[episode]])
    steps = agents.shape[0]
    n = world.n_agents
    states = CarState(
        agents=jnp.asarray(agents),
        goals=jnp.broadcast_to(run.start.goals[episode], (steps, n, 2)),
        obstacles=jnp.broadcast_to(run.start.obstacles[episode], (steps, world.n_obstacles, 2)),
        t=jnp.arange(steps, dtype=jnp.int32),
        invalid_action=jnp.zeros((steps, n), bool),
    )
    on_backup = ~run.steps.use_learned[episode]
    return episode_gif(world, states, path, highlight=on_backup, every=every, title=title)


def fig3(path: Path) -> Path:
    """Training curves of the shipped policies (the paper's Fig. 3), from their metrics CSVs."""
    from mamps.maddpg.plot import plot_curves
    from mamps.maddpg.policy import shipped_policy_path

    runs = []
    for agents, obstacles in ((3, 3), (3, 4), (4, 3), (4, 4)):
        metrics = shipped_policy_path(agents, obstacles).parent / "metrics.csv"
        if metrics.is_file():
            runs.append((f"{agents}A{obstacles}O", metrics))
    return plot_curves(runs, path, title="MADDPG training (shipped policies)")
