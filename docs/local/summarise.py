"""The tables of docs/local_policy.md from docs/local/*.json (and docs/scale/goal_nN_planned.json).

Usage, from the repository root: .venv/bin/python docs/local/summarise.py
"""

from __future__ import annotations

import json
from pathlib import Path

HERE = Path(__file__).parent
SCALE = HERE.parent / "scale"
COLUMNS = (
    "| N (episodes) | policy | shield | Pr(safe) | Pr(goal) [95% CI] | Pr(stuck) "
    "| backup fraction | steps to goal |"
)


def rows(path: Path) -> list[dict]:
    """The summary rows of an evaluation's JSON (none if it is missing)."""
    return json.loads(path.read_text())["rows"] if path.is_file() else []


def line(label: str, row: dict) -> str:
    """One table line of a summary row."""
    lo, hi = row["pr_goal_ci"]
    shield = "none" if row["method"] == "none" else f"{row['method']} ({row['backup']})"
    return (
        f"| {label} | {row['policy']} | {shield} | {row['pr_safe']:.3f} | "
        f"{row['pr_goal']:.3f} [{lo:.3f}, {hi:.3f}] | {row['pr_stuck']:.3f} | "
        f"{row['backup_fraction']:.3f} | {row['mean_steps_to_goal']:.0f} |"
    )


def main() -> None:
    """Print the table."""
    settings = ("3a3o", "3a4o", "4a3o", "4a4o")
    for suffix in ("", "_e100"):  # 500 episodes (local); 100 paired episodes (all three)
        print(COLUMNS)
        print("|---|---|---|---|---|---|---|---|")
        for setting in settings:
            for policy in ("local", "goal", "maddpg"):
                for row in rows(HERE / f"{policy}_{setting}{suffix}.json"):
                    print(line(f"{setting.upper()} ({row['episodes']})", row))
        print()
    print(COLUMNS)
    print("|---|---|---|---|---|---|---|---|")
    for n in (64, 256, 1024):
        for path in (
            HERE / f"local_n{n}.json",
            HERE / f"local_n{n}_e1.json",
            HERE / f"goal_n{n}_e1.json",
            SCALE / f"goal_n{n}_planned.json",
        ):
            for row in rows(path):
                print(line(f"{n} ({row['episodes']})", row))


if __name__ == "__main__":
    main()
