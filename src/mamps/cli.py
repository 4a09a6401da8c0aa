"""The `mamps` command: one subcommand per job, each a typed function read by tyro."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import tyro


def _commands() -> dict[str, Callable[..., Any]]:
    from mamps.demo import demo
    from mamps.maddpg.command import train_command

    return {
        "demo": demo,
        "train": train_command,
    }


def main(argv: Sequence[str] | None = None) -> None:
    """Entry point of the `mamps` console script."""
    tyro.extras.subcommand_cli_from_dict(_commands(), prog="mamps", args=argv)
