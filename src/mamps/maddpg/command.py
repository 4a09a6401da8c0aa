"""`mamps train`: the command-line front of the MADDPG trainer, read by tyro from dataclasses.

Every `TrainConfig` field is a flag (`--gamma`, `--batch-size`, ...), defaulting to the value
of the chosen `--preset` for the given `--agents`; the world's flags come from
`mamps.options`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro

from mamps.maddpg.config import PRESETS, TrainConfig, preset
from mamps.options import RewardFlags, WorldFlags, build_world, dataclass_flags, flag_message


@dataclasses.dataclass(frozen=True)
class TrainerFlags(TrainConfig):
    """The trainer (defaults: the values of --preset for --agents).

    The same fields as `TrainConfig`, validated as one after parsing, so that a refusal
    names the flag.
    """

    total_steps: Annotated[int, tyro.conf.arg(aliases=("--steps",))] = TrainConfig.total_steps
    """Environment steps (summed over the parallel worlds) to train for."""

    def __post_init__(self) -> None:
        """Checked by `config()` instead."""

    def config(self) -> TrainConfig:
        """The validated `TrainConfig` of these flags."""
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(TrainConfig)}
        try:
            return TrainConfig(**values)
        except ValueError as err:
            flags = dataclass_flags(TrainConfig, {"total_steps": "--steps"})
            raise ValueError(flag_message(str(err), flags)) from None


@dataclasses.dataclass(frozen=True)
class TrainCommand:
    """Train MADDPG in a car world and write the run (metrics, checkpoints, curve)."""

    agents: int
    """Number of agents N."""
    obstacles: int
    """Number of obstacles M."""
    out: Path
    """Output folder; an existing, non-empty one needs --force or --resume."""
    world: WorldFlags = WorldFlags()
    reward: RewardFlags = RewardFlags()
    disturbance: float = 0.0
    """D: on every training and held-out step each car slips by up to D times the distance it
    travels (drawn by --disturbance-mode), and a shield (--shield) assumes that bound (the
    robust MAMPS of docs/robust.md). 0: the exact world."""
    trainer: TrainerFlags = dataclasses.field(default_factory=lambda: trainer_flags("default", 3))
    resume: bool = False
    """Continue the run in --out from its last checkpoint (with the same flags)."""
    force: bool = False
    """Delete --out first if it exists."""
    progress: bool = True
    """Show the progress bar."""
    max_minutes: float | None = None
    """Stop (checkpointed, resumable) after this many minutes of training."""
    max_cpu_minutes: float | None = None
    """Stop (checkpointed, resumable) after this much CPU time (all cores, across resumes)."""
    algorithm: Literal["maddpg", "ppo"] = "maddpg"
    """maddpg: actors for this setting over full observations (the trainer flags above);
    ppo: one shared actor over each car's local observation, for worlds of any size, trained
    by PPO (docs/local_policy.md; its settings come from --ppo-config, --steps does not apply)."""
    ppo_config: Path | None = None
    """With --algorithm ppo: a JSON file of `mamps.ppo.PPOConfig` fields (a run's
    config.json, whose "train" entry is used, or a plain object); unset: the defaults."""
    observed_neighbours: int = 4
    """With --algorithm ppo: K, the nearest cars and obstacles each car observes."""
    sensing_radius: float = 1.0
    """With --algorithm ppo: the radius (m) of the local observation."""


def train_default(args: Sequence[str]) -> TrainCommand:
    """The defaults of `mamps train` for these arguments: the trainer of their --preset.

    The preset's values depend on the number of agents (the paper's networks are deeper for
    four), so both are read from `args` before tyro parses them; tyro checks them again.
    """
    name = _last_value(args, "--preset")
    agents = _last_value(args, "--agents")
    name = name if name in PRESETS else "default"
    n = int(agents) if agents is not None and agents.isdigit() and int(agents) >= 1 else 3
    return TrainCommand(
        agents=tyro.MISSING,
        obstacles=tyro.MISSING,
        out=tyro.MISSING,
        trainer=trainer_flags(name, n),
    )


def trainer_flags(name: str, n_agents: int) -> TrainerFlags:
    """The flags' values of the preset `name` for `n_agents` agents."""
    return TrainerFlags(**dataclasses.asdict(preset(name, n_agents)))


def _last_value(args: Sequence[str], flag: str) -> str | None:
    """The value of the last `flag VALUE` or `flag=VALUE` in `args`."""
    value = None
    for i, arg in enumerate(args):
        if arg == flag and i + 1 < len(args):
            value = args[i + 1]
        elif arg.startswith(flag + "="):
            value = arg[len(flag) + 1 :]
    return value


def train_command(cmd: TrainCommand) -> Path:
    """Run `mamps train`: build and check the world and the trainer, then train into --out."""
    from mamps.run_folder import Limits

    fields: dict[str, Any] = {**cmd.world.world_fields(), **cmd.reward.world_fields()}
    fields["disturbance"] = cmd.disturbance
    minutes = {"--max-minutes": cmd.max_minutes, "--max-cpu-minutes": cmd.max_cpu_minutes}
    for flag, value in minutes.items():
        if value is not None and not value > 0:
            raise ValueError(f"{flag} {value!r} is invalid: it must be > 0.")
    limits = Limits(
        seconds=None if cmd.max_minutes is None else 60 * cmd.max_minutes,
        cpu_seconds=None if cmd.max_cpu_minutes is None else 60 * cmd.max_cpu_minutes,
    )
    if cmd.algorithm == "ppo":
        from mamps.ppo.run import train as train_ppo

        world, ppo_cfg = _ppo_setup(cmd, fields)
        state: Any = train_ppo(
            world, ppo_cfg, Path(cmd.out), cmd.resume, cmd.force, cmd.progress, limits
        )
    else:
        from mamps.maddpg.run import train

        world = build_world(n_agents=cmd.agents, n_obstacles=cmd.obstacles, **fields)
        cfg = cmd.trainer.config()
        state = train(world, cfg, Path(cmd.out), cmd.resume, cmd.force, cmd.progress, limits)
    steps, updates = int(state.env_steps), int(state.updates)
    print(f"trained {steps} env steps, {updates} updates; wrote {cmd.out}")
    return Path(cmd.out)


def _ppo_setup(cmd: TrainCommand, fields: dict[str, Any]) -> tuple[Any, Any]:
    """The world and trainer config of `mamps train --algorithm ppo` (docs/local_policy.md)."""
    import json

    from mamps.ppo import PPOConfig

    values: dict[str, Any] = {}
    if cmd.ppo_config is not None:
        try:
            values = json.loads(Path(cmd.ppo_config).read_text())
        except (OSError, ValueError) as err:
            raise ValueError(f"--ppo-config {cmd.ppo_config}: unreadable ({err}).") from None
        values = values.get("train", values) if isinstance(values, dict) else values
        if not isinstance(values, dict):
            raise ValueError(f"--ppo-config {cmd.ppo_config} is not a JSON object.")
    try:
        cfg = PPOConfig(**values)
    except TypeError as err:
        raise ValueError(f"--ppo-config {cmd.ppo_config}: {err}.") from None
    try:
        world = build_world(
            n_agents=cmd.agents,
            n_obstacles=cmd.obstacles,
            observation="local",
            observed_neighbours=cmd.observed_neighbours,
            sensing_radius=cmd.sensing_radius,
            **fields,
        )
    except ValueError as err:
        local = {
            "observed_neighbours": "--observed-neighbours",
            "sensing_radius": "--sensing-radius",
        }
        raise ValueError(flag_message(str(err), local)) from None
    return world, cfg
