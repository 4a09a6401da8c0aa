"""Evaluate the shipped policies on 500 held-out episodes and collect the training costs.

Run from the repository root: `.venv/bin/python docs/training/summarise.py`. Writes
docs/training/results.json (docs/training.md quotes its paper-recipe rows): the paper-recipe
policies without a shield, and the shield-trained ones under the MAMPS shield they were
trained with (their checkpoint's backup) and without a shield.
"""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path

from mamps.baselines import observation_policy
from mamps.cars import CarWorld
from mamps.evaluate import evaluate_episodes
from mamps.maddpg.policy import load_policy, setting_name, shipped_policy_path, shipped_world
from mamps.named import SETTINGS
from mamps.run_folder import eval_keys
from mamps.shield import Shield

HERE = Path(__file__).parent
EPISODES = 500
EVAL_SEED = 2026
"""Seed of the held-out episodes (the EVAL stream, which training never draws from)."""


def main() -> None:
    """Evaluate every shipped policy and write results.json."""
    results = {}
    keys = eval_keys(EVAL_SEED, EPISODES)
    for (n, m), shielded in [(s, False) for s in SETTINGS] + [(s, True) for s in SETTINGS]:
        name = setting_name(n, m) + ("_shielded" if shielded else "")
        world = shipped_world(n, m, shielded) if shielded else CarWorld(n_agents=n, n_obstacles=m)
        policy = observation_policy(world, load_policy(n, m, shielded=shielded))
        t0 = time.perf_counter()
        res = evaluate_episodes(world, policy, None, keys=keys).metrics
        row = {
            "pr_goal": res["pr_goal"],
            "pr_safe": res["pr_safe"],
            "pr_stuck": res["pr_stuck"],
            "mean_return": res["mean_return"],
            "episodes": EPISODES,
        }
        if shielded:
            under = evaluate_episodes(world, policy, Shield(world, "mamps"), keys=keys).metrics
            row.update(
                backup=world.backup_name,
                mamps_pr_goal=under["pr_goal"],
                mamps_pr_safe=under["pr_safe"],
                mamps_pr_stuck=under["pr_stuck"],
                mamps_intervention=under["backup_fraction"],
            )
        row["eval_seconds"] = time.perf_counter() - t0
        metrics = shipped_policy_path(n, m, shielded).parent / "metrics.csv"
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
    print(markdown_table({k: v for k, v in results.items() if "mamps_pr_goal" not in v}))
    print(shielded_table({k: v for k, v in results.items() if "mamps_pr_goal" in v}))


def shielded_table(results: dict[str, dict[str, float]]) -> str:
    """The README's table of the shield-trained policies, under MAMPS and without a shield."""
    lines = [
        "| setting | MAMPS Pr(goal) | MAMPS Pr(safe) | MAMPS Pr(stuck) | intervention rate "
        "| unshielded Pr(goal) | unshielded Pr(safe) | env steps | wall | env-steps/s |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in results.items():
        lines.append(
            f"| {name.split('_')[0].upper()} | {r['mamps_pr_goal']:.3f} | {r['mamps_pr_safe']:.3f} "
            f"| {r['mamps_pr_stuck']:.3f} | {r['mamps_intervention']:.3f} | {r['pr_goal']:.3f} "
            f"| {r['pr_safe']:.3f} | {r.get('env_steps', 0):,} | {r.get('wall_s', 0) / 60:.1f} min "
            f"| {r.get('steps_per_s', 0):.0f} |"
        )
    return "\n".join(lines)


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
