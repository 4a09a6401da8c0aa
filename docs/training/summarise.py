"""Evaluate the shipped policies on 500 held-out episodes and collect the training costs.

Run from the repository root: `.venv/bin/python docs/training/summarise.py`. Writes
docs/training/results.json, which docs/training/README.md quotes.
"""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path

from mamps.cars import CarWorld
from mamps.maddpg.evaluation import eval_keys, evaluate_policy
from mamps.maddpg.policy import load_policy, setting_name, shipped_policy_path

HERE = Path(__file__).parent
EPISODES = 500
EVAL_SEED = 2026
"""Seed of the held-out episodes (the EVAL stream, which training never draws from)."""


def main() -> None:
    """Evaluate every shipped policy and write results.json."""
    results = {}
    for n, m in ((3, 3), (3, 4), (4, 3), (4, 4)):
        name = setting_name(n, m)
        world = CarWorld(n_agents=n, n_obstacles=m)
        t0 = time.perf_counter()
        res = evaluate_policy(world, load_policy(n, m), eval_keys(EVAL_SEED, EPISODES))
        row = {
            "pr_goal": res.pr_goal,
            "pr_safe": res.pr_safe,
            "mean_return": res.mean_return,
            "episodes": EPISODES,
            "eval_seconds": time.perf_counter() - t0,
        }
        metrics = shipped_policy_path(n, m).parent / "metrics.csv"
        if metrics.is_file():
            with open(metrics, newline="") as f:
                last = list(csv.DictReader(f))[-1]
            row.update(
                env_steps=int(float(last["env_steps"])),
                updates=int(float(last["updates"])),
                wall_s=float(last["wall_s"]),
                cpu_s=float(last["cpu_s"] or 0),
                steps_per_s=float(last["env_steps"]) / float(last["wall_s"]),
            )
        results[name] = row
        print(name, json.dumps(row))
    (HERE / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    print(markdown_table(results))


def markdown_table(results: dict[str, dict[str, float]]) -> str:
    """The README's table of quality and cost per setting."""
    lines = [
        "| setting | Pr(goal) | Pr(safe) | env steps | updates | wall | CPU | env-steps/s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, r in results.items():
        lines.append(
            f"| {name.upper()} | {r['pr_goal']:.3f} | {r['pr_safe']:.3f} | "
            f"{r.get('env_steps', 0):,} | {r.get('updates', 0):,} | "
            f"{r.get('wall_s', 0) / 60:.1f} min | {r.get('cpu_s', 0) / 60:.1f} min | "
            f"{r.get('steps_per_s', 0):.0f} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    main()
