"""Rank candidate checkpoints on the held-out EVAL stream, under the shield they trained with.

Run from the repository root:
`.venv/bin/python docs/training/rank_checkpoints.py runs/a/best_policy.eqx runs/a/policy.eqx ...`

The rule that picks which shield-trained file ships (docs/training.md): 500 episodes
from `eval_keys(2026, 500)` (a stream neither training nor `mamps reproduce` draws from),
under MAMPS with each checkpoint's own world (its backup), Pr(goal) with its 95% Wilson
interval, Pr(stuck), Pr(safe) and the intervention rate; then the same episodes unshielded.
A checkpoint trained in a disturbed world (`mamps train --disturbance D`) is ranked in it:
its slips drawn as in its training (`disturbance_mode`), the shield assuming D;
`--disturbance D --disturbance-mode M` ranks every checkpoint in such a world instead.
A folder stands for its `best_policy.eqx` and `policy.eqx`.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from summarise import EPISODES, EVAL_SEED

from mamps import checkpoint as ckpt
from mamps.baselines import observation_policy
from mamps.disturbances import DISTURBANCE_MODES, make_disturbance
from mamps.evaluate import evaluate_episodes, wilson_interval
from mamps.maddpg.policy import load_policy_file
from mamps.run_folder import eval_keys
from mamps.shield import Shield


def candidates(paths: list[str]) -> list[Path]:
    """The checkpoint files named, a folder standing for its two policy files."""
    found: list[Path] = []
    for name in paths:
        path = Path(name)
        if path.is_dir():
            found += [p for p in (path / "best_policy.eqx", path / "policy.eqx") if p.is_file()]
        else:
            found.append(path)
    return found


def main() -> None:
    """Print the table of the candidates named on the command line."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("paths", nargs="+", help="checkpoint files or run folders")
    parser.add_argument("--episodes", type=int, default=EPISODES)
    parser.add_argument("--disturbance", type=float, default=None, help="D for every file")
    parser.add_argument("--disturbance-mode", choices=DISTURBANCE_MODES, default=None)
    args = parser.parse_args()
    keys = eval_keys(EVAL_SEED, args.episodes)
    print("| checkpoint | env steps | MAMPS Pr(goal) [95% CI] | Pr(stuck) | Pr(safe) "
          "| intervention | unshielded Pr(goal) / Pr(safe) |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    for path in candidates(args.paths):
        header, _ = ckpt.read_header(path)
        world = header.world_config()
        if args.disturbance is not None:
            world = dataclasses.replace(world, disturbance=args.disturbance)
        mode = args.disturbance_mode or header.train_config().disturbance_mode
        policy = observation_policy(world, load_policy_file(path))
        slips = make_disturbance(world, mode)
        shield = Shield(world, "mamps")
        under = evaluate_episodes(world, policy, shield, keys=keys, disturb=slips).metrics
        free = evaluate_episodes(world, policy, None, keys=keys, disturb=slips).metrics
        agents = args.episodes * world.n_agents
        low, high = wilson_interval(round(under["pr_goal"] * agents), agents)
        print(
            f"| {path} | {header.env_steps:,} | {under['pr_goal']:.3f} [{low:.3f}, {high:.3f}] "
            f"| {under['pr_stuck']:.3f} | {under['pr_safe']:.3f} "
            f"| {under['backup_fraction']:.3f} | {free['pr_goal']:.3f} / {free['pr_safe']:.3f} |"
        )


if __name__ == "__main__":
    main()
