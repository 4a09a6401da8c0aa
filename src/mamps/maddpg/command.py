"""`mamps train`: the command-line front of the MADDPG trainer."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Literal

from mamps.cars import BackupName, CarWorld
from mamps.maddpg.config import preset as make_preset


def train_command(
    agents: int,
    obstacles: int,
    out: Path,
    preset: Literal["default", "paper"] = "default",
    steps: int | None = None,
    seed: int = 0,
    resume: bool = False,
    force: bool = False,
    eval_episodes: int | None = None,
    progress: bool = True,
    max_minutes: float | None = None,
    max_cpu_minutes: float | None = None,
    collision_weight: float | None = None,
    bonus_weight: float | None = None,
    bonus_radius: float | None = None,
    backup: BackupName = "swerve",
    shield: Literal["none", "naive", "mamps"] = "none",
    learn_from: Literal["executed", "proposed"] = "executed",
    intervention_weight: float = 0.0,
) -> Path:
    """Train MADDPG in the default car world and write the run (metrics, checkpoints, curve).

    Args:
        agents: Number of agents N.
        obstacles: Number of obstacles M.
        out: Output folder; an existing, non-empty one needs --force or --resume.
        preset: Trainer preset: "default" (ours, faster) or "paper" (the Appendix's values).
        steps: Environment steps to train for (default: the preset's total_steps).
        seed: Seed of the networks, the exploration and the worlds.
        resume: Continue the run in `out` from its last checkpoint.
        force: Delete `out` first if it exists.
        eval_episodes: Held-out episodes per evaluation (default: the preset's).
        progress: Show the progress bar.
        max_minutes: Stop (checkpointed, resumable) after this many minutes of training.
        max_cpu_minutes: Stop (checkpointed, resumable) after this much CPU time (all cores
            together, counted across resumes).
        collision_weight: The reward's lambda' (penalty per contact), default the world's 1.0.
        bonus_weight: The reward's lambda (bonus at the goal), default the world's 1.0.
        bonus_radius: The reward's epsilon (distance that earns the bonus), default 0.15.
        backup: The world's backup policy: "swerve" (brake while steering away from the
            nearest object ahead) or "brake" (the paper's, straight).
        shield: Train under a shield: "none" (the paper's recipe), "naive" or "mamps".
            Collection and the held-out evaluations (and so best_policy.eqx) run under it.
        learn_from: With a shield, the action stored for learning: "executed" or "proposed".
        intervention_weight: With a shield, reward penalty per agent-step whose proposal was
            replaced by the backup.
    """
    from mamps.maddpg.run import train

    if steps is not None and (not isinstance(steps, int) or steps < 1):
        raise ValueError(f"--steps {steps!r} is invalid: it must be an integer >= 1.")
    world = CarWorld(n_agents=agents, n_obstacles=obstacles, backup_policy=backup)
    reward: dict[str, Any] = {
        k: v
        for k, v in (
            ("collision_weight", collision_weight),
            ("bonus_weight", bonus_weight),
            ("bonus_radius", bonus_radius),
        )
        if v is not None
    }
    world = dataclasses.replace(world, **reward)  # validated by CarWorld
    overrides: dict[str, Any] = {
        "seed": seed,
        "shield": shield,
        "learn_from": learn_from,
        "intervention_weight": intervention_weight,
    }
    if steps is not None:
        overrides["total_steps"] = steps
    if eval_episodes is not None:
        overrides["eval_episodes"] = eval_episodes
    cfg = make_preset(preset, agents, **overrides)
    if max_minutes is not None and not max_minutes > 0:
        raise ValueError(f"--max-minutes {max_minutes!r} is invalid: it must be > 0.")
    if max_cpu_minutes is not None and not max_cpu_minutes > 0:
        raise ValueError(f"--max-cpu-minutes {max_cpu_minutes!r} is invalid: it must be > 0.")
    max_seconds = None if max_minutes is None else 60 * max_minutes
    max_cpu_seconds = None if max_cpu_minutes is None else 60 * max_cpu_minutes
    state = train(
        world,
        cfg,
        Path(out),
        resume=resume,
        force=force,
        progress=progress,
        max_seconds=max_seconds,
        max_cpu_seconds=max_cpu_seconds,
    )
    print(f"trained {int(state.env_steps)} env steps, {int(state.updates)} updates; wrote {out}")
    return Path(out)
