"""One table and one plot of every comparison run under docs/compare/.

Each run's folder holds its compare.json, written by the `mamps compare` command named in
its compare.md.

Run from the repository root: `.venv/bin/python docs/compare/combine.py`; writes
docs/compare/compare.md and docs/compare/compare.png, and prints each run's short table
(the columns of docs/filters.md) with its command, and the rows against the targets.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from mamps.compare import plot
from mamps.experiments import markdown_table

HERE = Path(__file__).parent
ORDER = ("3a3o", "3a4o", "4a3o", "4a4o", "maddpg", "n64", "n256")
"""The runs' folders (the CBF gain sweep, alpha/, stays apart)."""
POLICIES = ("goal", "maddpg-shielded", "maddpg")
"""The order of the policies within a setting."""


def short_table(rows: list[dict[str, Any]]) -> str:
    """The rows in the columns of docs/filters.md."""
    head = (
        "| setting | policy (episodes) | method | Pr(safe) [95% CI] | Pr(goal) [95% CI] | "
        "Pr(stuck) | intervention | infeasible QP | decision us, median / p99 |\n"
        "|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = []
    for r in rows:
        method = _label(r)
        infeasible = r["infeasible_fraction"]
        infeasible = "-" if infeasible is None or math.isnan(infeasible) else f"{infeasible:.3f}"
        lines.append(
            f"| {r['agents']}A{r['obstacles']}O | {r['policy']} ({r['episodes']}) | {method} | "
            f"{_ci(r, 'pr_safe')} | {_ci(r, 'pr_goal')} | {r['pr_stuck']:.3f} | "
            f"{r['backup_fraction']:.3f} | {infeasible} | "
            f"{r['latency_us_median']:.0f} / {r['latency_us_p99']:.0f} |"
        )
    return head + "\n".join(lines) + "\n"


def targets_table(rows: list[dict[str, Any]]) -> str:
    """Per setting and policy: who is safe in every agent-episode, and MAMPS's Pr(goal) gap.

    The gap is the best filter's Pr(goal) (every method but none) less MAMPS's.
    """
    head = (
        "| setting | policy (episodes) | filters with Pr(safe) = 1 | MAMPS Pr(goal) | "
        "best filter's Pr(goal) | gap |\n|---|---|---|---|---|---|\n"
    )
    groups: dict[tuple[str, str, int], list[dict[str, Any]]] = {}
    for r in rows:
        key = (f"{r['agents']}A{r['obstacles']}O", r["policy"], r["episodes"])
        groups.setdefault(key, []).append(r)
    lines = []
    for (setting, policy, episodes), group in groups.items():
        filters = [r for r in group if r["method"] != "none"]
        mamps = [r for r in filters if r["method"] == "mamps"]
        if not mamps:
            continue
        safe = [_label(r) for r in filters if r["pr_safe"] == 1.0]
        best = max(filters, key=lambda r: r["pr_goal"])
        gap = best["pr_goal"] - mamps[0]["pr_goal"]
        lines.append(
            f"| {setting} | {policy} ({episodes}) | {', '.join(safe) or '-'} | "
            f"{mamps[0]['pr_goal']:.3f} | {best['pr_goal']:.3f} ({_label(best)}) | {gap:.3f} |"
        )
    return head + "\n".join(lines) + "\n"


def _label(row: dict[str, Any]) -> str:
    if row["method"] == "mamps":
        return f"mamps ({row['backup']})"
    if row.get("alpha") is not None:
        return f"{row['method']} (alpha {row['alpha']:g})"
    return row["method"]


def _ci(row: dict[str, Any], key: str) -> str:
    low, high = row[f"{key}_ci"]
    return f"{row[key]:.3f} [{low:.3f}, {high:.3f}]"


def _order(row: dict[str, Any]) -> tuple[int, int, int]:
    policy = POLICIES.index(row["policy"]) if row["policy"] in POLICIES else len(POLICIES)
    return (row["agents"] > 4, row["agents"] * 100 + row["obstacles"], policy)


def main() -> None:
    """Write compare.md and compare.png from the runs' folders; print the short tables."""
    rows, commands = [], []
    for name in ORDER:
        folder = HERE / name
        if not (folder / "compare.json").is_file():
            continue
        run = json.loads((folder / "compare.json").read_text())["rows"]
        made = (folder / "compare.md").read_text().split("Produced by `")[1].split("`")[0]
        commands.append(f"- {name}/: `{made}`")
        rows += run
        print(f"`{made}` ([compare/{name}/](compare/{name}/)):\n\n{short_table(run)}")
    rows.sort(key=_order)  # stable: each run's methods keep their order
    (HERE / "compare.md").write_text(
        "# MAMPS beside CBF-QP and ORCA: every run\n\n"
        + "\n".join(commands)
        + "\n\n"
        + markdown_table(rows)
    )
    plot(rows, HERE / "compare.png")
    print(f"Against the targets:\n\n{targets_table(rows)}")


if __name__ == "__main__":
    main()
