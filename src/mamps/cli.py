"""The `mamps` command: one subcommand per job, each a typed function read by tyro."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import tyro


def _commands() -> dict[str, Callable[..., Any]]:
    from mamps.demo import demo
    from mamps.experiments import evaluate_command, reproduce_command
    from mamps.maddpg.command import train_command

    return {
        "demo": demo,
        "evaluate": evaluate_command,
        "reproduce": reproduce_command,
        "train": train_command,
    }


def main(argv: Sequence[str] | None = None) -> None:
    """Entry point of the `mamps` console script."""
    import jax

    # The command owns its process, so it can turn off JAX's CPU async dispatch, which costs
    # tens of microseconds on every call of a program with a loop (batch-1 shield latency).
    jax.config.update("jax_cpu_enable_async_dispatch", False)
    tyro.extras.subcommand_cli_from_dict(_commands(), prog="mamps", args=argv)
