"""Training-curve figures from metrics CSV files (matplotlib, Agg backend)."""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path


def read_metrics(path: Path) -> dict[str, list[float]]:
    """Columns of a metrics CSV as float lists (blank cells become nan)."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return {}
    return {k: [float(r[k]) if r[k] != "" else math.nan for r in rows] for k in rows[0]}


def plot_curves(
    runs: Sequence[tuple[str, Path]],
    out: Path,
    title: str = "",
    x: str = "env_steps",
    evaluated: str = "no shield",
) -> Path:
    """Training return and held-out Pr(goal)/Pr(safe) of one or more runs on shared axes.

    Args:
        runs: (label, metrics CSV path) pairs.
        out: PNG path to write.
        title: Figure title.
        x: Column for the horizontal axis ("env_steps", "updates", "wall_s" or "cpu_s").
        evaluated: How the held-out episodes ran, for the panel title ("no shield", ...).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_ret, ax_pr) = plt.subplots(1, 2, figsize=(11, 4))
    for i, (label, path) in enumerate(runs):
        m = read_metrics(path)
        if not m:
            continue
        colour = f"C{i}"
        pts = [(a, b) for a, b in zip(m[x], m["train_return"], strict=True) if math.isfinite(b)]
        if pts:
            ax_ret.plot(*zip(*pts, strict=True), color=colour, label=label)
        for col, style, name in (
            ("eval_pr_goal", "-", "Pr(goal)"),
            ("eval_pr_safe", "--", "Pr(safe)"),
            ("eval_intervention", ":", "intervention rate"),
        ):
            pts = [(a, b) for a, b in zip(m[x], m.get(col, []), strict=False) if math.isfinite(b)]
            if pts:
                ax_pr.plot(
                    *zip(*pts, strict=True),
                    style,
                    color=colour,
                    marker=".",
                    label=f"{label} {name}" if label else name,
                )
    xlabel = {
        "env_steps": "environment steps",
        "wall_s": "wall-clock seconds",
        "cpu_s": "CPU seconds (all cores)",
        "updates": "gradient updates",
    }.get(x, x)
    ax_ret.set(
        xlabel=xlabel, ylabel="mean episode return per agent (training)", title="training return"
    )
    ax_pr.set(
        xlabel=xlabel,
        ylabel="probability",
        ylim=(-0.02, 1.02),
        title=f"held-out episodes, {evaluated}",
    )
    for ax in (ax_ret, ax_pr):
        ax.grid(alpha=0.3)
        if any(label for label in ax.get_legend_handles_labels()[1]):
            ax.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def plot_curve(metrics: Path, out: Path, title: str = "", evaluated: str = "no shield") -> Path:
    """The training curve of a single run (like the paper's Fig. 3)."""
    return plot_curves([("", metrics)], out, title=title, evaluated=evaluated)
