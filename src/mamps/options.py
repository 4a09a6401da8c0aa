"""Command-line options shared by `mamps train` and `mamps evaluate`, and errors in flag terms.

The commands read the world from these dataclasses (tyro turns each field into a flag) and
build it with `build_world`, which words `CarWorld`'s refusals in the flags' names
("use --arena-half-width >= 1.055"), so a user can act on them.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Mapping
from typing import Annotated, Any, Literal

import tyro

from mamps.cars import BackupChoice, CarWorld

WORLD_FLAGS: dict[str, str] = {
    "n_agents": "--agents",
    "n_obstacles": "--obstacles",
    "arena_half_width": "--arena-half-width",
    "episode_steps": "--episode-steps",
    "safety": "--safety",
    "margin": "--margin",
    "backup_policy": "--backup",
    "disturbance": "--disturbance",
    "collision_weight": "--collision-weight",
    "bonus_weight": "--bonus-weight",
    "bonus_radius": "--bonus-radius",
}
"""The `CarWorld` fields the commands set, and their flags."""


def _default(name: str) -> Any:
    """`tyro.conf.arg` that shows a `CarWorld` field's default as the flag's."""
    return tyro.conf.arg(help_behavior_hint=f"(default: {getattr(CarWorld, name)})")


@dataclasses.dataclass(frozen=True)
class WorldFlags:
    """The world's size, episode length and safety check, and the shields' backup.

    Unset, each is the world's default, or for a trained policy its checkpoint's.
    """

    arena_half_width: Annotated[float | None, _default("arena_half_width")] = None
    """Objects are placed in [-w, w]^2 (the paper's w is 1); more of them need a larger w."""
    episode_steps: Annotated[int | None, _default("episode_steps")] = None
    """Steps per episode (of dt = 0.025 s each): the episodes trained on and evaluated end here."""
    safety: Annotated[Literal["swept", "sampled"] | None, _default("safety")] = None
    """The safety check: "swept" (no contact between samples either) or "sampled" (the paper's)."""
    margin: Annotated[float | None, _default("margin")] = None
    """Safety margin m added to every contact distance."""
    backup: Annotated[BackupChoice | None, _default("backup_policy")] = None
    """The shields' backup: "swerve" (brake, steering away from what is ahead), "planned"
    (the swerve's steering decided before each step and held: the broad phase covers it, for
    64 cars and more), "auto" (the swerve up to 64 cars, planned beyond), "committed" (the
    swerve, holding a full-lock steering once taken: for a shield assuming slips) or
    "brake"."""

    def world_fields(self) -> dict[str, Any]:
        """The `CarWorld` fields these flags set (the unset ones left out)."""
        values = {
            "arena_half_width": self.arena_half_width,
            "episode_steps": self.episode_steps,
            "safety": self.safety,
            "margin": self.margin,
            "backup_policy": self.backup,
        }
        return {k: v for k, v in values.items() if v is not None}


@dataclasses.dataclass(frozen=True)
class RewardFlags:
    """The reward's weights (the paper leaves them open)."""

    collision_weight: Annotated[float | None, _default("collision_weight")] = None
    """lambda': penalty per robot or obstacle an agent touches."""
    bonus_weight: Annotated[float | None, _default("bonus_weight")] = None
    """lambda: bonus on each step an agent is within --bonus-radius of its goal."""
    bonus_radius: Annotated[float | None, _default("bonus_radius")] = None
    """epsilon: distance to the goal that earns the bonus."""

    def world_fields(self) -> dict[str, Any]:
        """The `CarWorld` fields these flags set (the unset ones left out)."""
        values = dataclasses.asdict(self)
        return {k: v for k, v in values.items() if v is not None}


def build_world(base: CarWorld | None = None, **fields: Any) -> CarWorld:
    """`base` (default: the default world) with `fields` replaced; refusals name the flags."""
    try:
        return CarWorld(**fields) if base is None else dataclasses.replace(base, **fields)
    except ValueError as err:
        raise ValueError(flag_message(str(err), WORLD_FLAGS)) from None


def flag_message(message: str, flags: Mapping[str, str]) -> str:
    """`message` with each `name=value` and `name >= x` of a field in `flags` in flag terms.

    "arena_half_width=1.0 is too small ...; use arena_half_width >= 1.055." becomes
    "--arena-half-width 1.0 is too small ...; use --arena-half-width >= 1.055."
    """
    for name, flag in flags.items():
        message = re.sub(rf"(?<![\w.-]){name}=", f"{flag} ", message)
        message = re.sub(rf"(?<![\w.-]){name}(?= [<>]=? )", flag, message)
    return message


def dataclass_flags(cls: type, renames: Mapping[str, str] | None = None) -> dict[str, str]:
    """Field name -> flag (`--field-name`, or as renamed) for a dataclass read by tyro."""
    renames = renames or {}
    return {
        f.name: renames.get(f.name, "--" + f.name.replace("_", "-"))
        for f in dataclasses.fields(cls)
    }
