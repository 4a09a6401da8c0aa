"""Tables and the plot of the robust-MAMPS experiment, from the rows `docs/robust/run.sh` wrote.

Run: `.venv/bin/python docs/robust/summarise.py` (prints docs/robust.md's three tables, writes
docs/robust/price.png).
"""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

HERE = Path(__file__).resolve().parent
DISTURBANCES = ("0", "0.01", "0.02", "0.05", "0.1")


def row(name: str) -> dict | None:
    """The summary row of docs/robust/NAME.json, or None if it was not run."""
    path = HERE / f"{name}.json"
    return json.loads(path.read_text())["rows"][0] if path.is_file() else None


def guarantee_table() -> str:
    """Robust (D2 = D) against nominal (D2 = 0) shields on a D = 0.05 world."""
    lines = [
        "| setting | policy | backup | shield assumes | Pr(safe) | agent-episodes with a contact"
        " | certified | Pr(goal) | Pr(stuck) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for setting in ("4a4o", "6a4o"):
        for policy in ("adversarial", "random", "nan"):
            for backup in ("brake", "swerve", "committed"):
                for d2 in ("0.05", "0"):
                    r = row(f"guarantee_{setting}_{policy}_{backup}_d2_{d2}")
                    if r is None:
                        continue
                    trials = r["agents"] * r["episodes"]
                    unsafe = round((1 - r["pr_safe"]) * trials)
                    lines.append(
                        f"| {setting.upper()} | {policy} | {backup} | D2 = {d2} "
                        f"| {r['pr_safe']:.3f} | {unsafe} of {trials} "
                        f"| {r['certified_fraction']:.3f} | {r['pr_goal']:.3f} "
                        f"| {r['pr_stuck']:.3f} |"
                    )
    return "\n".join(lines)


def against_d(columns: list[tuple[str, str, str, str]], series: dict) -> str:
    """A table of Pr(goal) [95% CI] (Pr(safe), Pr(stuck)) against D, one row per D.

    `columns`: (header, file stem, slip mode, plotted series label); a cell reads
    docs/robust/{stem}_{mode}_d_{D}.json, the adversarial file at D = 0 (no slips to draw
    there). Each value found is added to `series[(label, mode)]`.
    """
    lines = [
        "| D | " + " | ".join(column[0] for column in columns) + " |",
        "|---" * (len(columns) + 1) + "|",
    ]
    for d in DISTURBANCES:
        cells = []
        for _, stem, mode, label in columns:
            r = row(f"{stem}_{'adversarial' if d == '0' else mode}_d_{d}")
            if r is None:
                cells.append("-")
                continue
            lo, hi = r["pr_goal_ci"]
            cells.append(
                f"{r['pr_goal']:.3f} [{lo:.3f}, {hi:.3f}] "
                f"(safe {r['pr_safe']:.3f}, stuck {r['pr_stuck']:.3f})"
            )
            series.setdefault((label, mode), []).append((float(d), r["pr_goal"]))
        lines.append(f"| {d} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def price_table() -> tuple[str, dict]:
    """Pr(goal) against D (D2 = D) per backup and slip mode, and the plotted series."""
    series: dict[tuple[str, str], list[tuple[float, float]]] = {}
    columns = [
        (f"{backup}, {'adversarial slips' if first else mode}", f"price_{backup}", mode, backup)
        for backup in ("swerve", "committed", "brake")
        for first, mode in ((backup == "swerve", "adversarial"), (False, "random"))
    ]
    return against_d(columns, series), series


TRAINED = {"trained_robust": "committed, trained under it at D = 0.01"}
"""The policies trained under the committed backup's shield (file stem: plotted label): in a
world slipping by up to D = 0.01."""


def trained_table(series: dict, stem: str) -> str:
    """A policy trained under the committed backup's shield (`TRAINED`), against D (D2 = D)."""
    columns = [(f"{mode} slips", stem, mode, TRAINED[stem]) for mode in ("adversarial", "random")]
    return against_d(columns, series)


def plot(series: dict) -> Path:
    """docs/robust/price.png: Pr(goal) against D per backup and slip mode."""
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for (backup, mode), points in sorted(series.items()):
        xs, ys = zip(*points, strict=True)
        style = "-" if mode == "adversarial" else "--"
        ax.plot(xs, ys, style, marker="o", label=f"{backup}, {mode} slips")
    ax.set_xlabel("disturbance bound D (slip / distance travelled)")
    ax.set_ylabel("Pr(goal), MAMPS with D2 = D")
    ax.set_ylim(0, 1)
    ax.set_title("4A4O shield-trained policy: the price of robustness")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = HERE / "price.png"
    fig.savefig(path, dpi=120)
    return path


if __name__ == "__main__":
    print(guarantee_table())
    print()
    table, series = price_table()
    print(table)
    print()
    for stem in TRAINED:
        print(trained_table(series, stem))
        print()
    print(f"\nwrote {plot(series)}")
