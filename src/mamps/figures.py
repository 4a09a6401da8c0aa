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
from mamps.episode import Episode  # noqa: E402

METHOD_LABELS = {
    "none": "MADDPG",
    "naive": "MADDPG+Naive",
    "mamps": "MADDPG+MAMPS",
    "exact": "MADDPG+Exact",
}


def row_label(row: dict[str, Any]) -> str:
    """A results row's legend label, such as "MADDPG+MAMPS (swerve)".

    The paper's rows (the paper's policy, brake backup) keep the paper's names.
    """
    policy = {"maddpg": "MADDPG", "maddpg-shielded": "Shield-trained"}.get(
        row["policy"], row["policy"]
    )
    method = METHOD_LABELS.get(row["method"], row["method"]).replace("MADDPG", policy)
    backup = row.get("backup", "brake")
    if row["method"] == "none" or (row["policy"] == "maddpg" and backup == "brake"):
        return method
    return f"{method} ({backup})"


def file_label(label: str) -> str:
    """A row label as a file name part: "MADDPG+MAMPS (swerve)" -> "maddpg_mamps_swerve"."""
    return "_".join("".join(c if c.isalnum() else " " for c in label.lower()).split())


def fig4(rows: Sequence[dict[str, Any]], path: Path) -> Path:
    """Pr(safe) and Pr(reach goal) per setting and row label, with 95% intervals."""
    settings = list(dict.fromkeys(f"{r['agents']}A{r['obstacles']}O" for r in rows))
    methods = list(dict.fromkeys(row_label(r) for r in rows))
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.2))
    width = 0.8 / len(methods)
    x = np.arange(len(settings))
    for ax, metric, label in (
        (axes[0], "pr_safe", "Pr(safe)"),
        (axes[1], "pr_goal", "Pr(reach goal)"),
    ):
        for k, method in enumerate(methods):
            by = {f"{r['agents']}A{r['obstacles']}O": r for r in rows if row_label(r) == method}
            vals = np.array([by[s][metric] for s in settings])
            ci = np.array([by[s][metric + "_ci"] for s in settings])
            err = np.stack([vals - ci[:, 0], ci[:, 1] - vals])
            ax.bar(
                x + (k - (len(methods) - 1) / 2) * width,
                vals,
                width,
                yerr=err,
                capsize=2,
                label=method,
            )
        ax.set_xticks(x, settings)
        ax.set_ylim(0, 1.05)
        ax.set_ylabel(label)
        ax.grid(axis="y", alpha=0.3)
    handles, labels = axes[1].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 4), fontsize=8)
    fig.tight_layout(rect=(0, 0.06 * (1 + (len(labels) - 1) // 4), 1, 1))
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
    on_backup = ~np.asarray(run.steps.use_learned[episode])
    return episode_gif(world, states, path, highlight=on_backup, every=every, title=title)


def fig3(path: Path) -> Path:
    """Training curves of the shipped policies (the paper's Fig. 3), from their metrics CSVs."""
    from mamps.maddpg.plot import plot_curves
    from mamps.maddpg.policy import shipped_policy_path
    from mamps.named import SETTINGS

    runs = []
    for agents, obstacles in SETTINGS:
        metrics = shipped_policy_path(agents, obstacles).parent / "metrics.csv"
        if metrics.is_file():
            runs.append((f"{agents}A{obstacles}O", metrics))
    return plot_curves(runs, path, title="MADDPG training (shipped policies)")


def fig2(path: Path, lookahead: int = 60) -> Path:
    """The paper's Fig. 2: the same state under the naive shield and MAMPS.

    Panels: the start with the learned actions' predicted paths, then each shield's decision
    (agents on the backup highlighted) with the paths it commits to: the chosen action, then
    the backup policy for `lookahead` steps.
    """
    import jax

    from mamps.render import draw_state
    from mamps.scenarios import fig2_actions, fig2_state
    from mamps.shield import Shield

    world = CarWorld(n_agents=3, n_obstacles=3, backup_policy="brake")  # the paper's figure
    state, learned = fig2_state(world), fig2_actions(world)
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.6))
    panels: list[tuple[str, Any, np.ndarray | None]] = [
        ("learned actions, held: the middle car hits the obstacle", learned, None)
    ]
    for method in ("naive", "mamps"):
        actions, info = jax.jit(Shield(world, method=method))(state, learned)
        kept = int(np.sum(info.use_learned))
        panels.append(
            (
                f"{METHOD_LABELS[method]}: {kept} of 3 keep the learned action",
                actions,
                ~np.asarray(info.use_learned),
            )
        )
    for ax, (title, actions, on_backup) in zip(axes, panels, strict=True):
        draw_state(world, state, ax=ax, highlight=on_backup, title=title)
        path_xy = _committed_path(world, state, actions, lookahead, hold=on_backup is None)
        for i in range(world.n_agents):
            ax.plot(path_xy[:, i, 0], path_xy[:, i, 1], ":", color="k", lw=1)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _committed_path(
    world: CarWorld, state: CarState, actions: Any, steps: int, hold: bool
) -> np.ndarray:
    """Positions (steps + 2, N, 2) after `actions`, then the backup (or `actions`, held)."""
    import jax

    nxt = world.step(state, actions)

    def body(s: CarState, _: None) -> tuple[CarState, Any]:
        s = world.step(s, actions if hold else world.backup(s))
        return s, s.positions

    _, rest = jax.lax.scan(body, nxt, None, length=steps)
    return np.concatenate(
        [np.asarray(state.positions)[None], np.asarray(nxt.positions)[None], np.asarray(rest)]
    )
