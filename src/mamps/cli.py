"""The `mamps` command: one subcommand per job, each read by tyro from a dataclass.

A refusal of the user's input (a `ValueError`: a bad flag value, an unknown policy, an arena
too small, a corrupted checkpoint, an output that exists) prints `mamps: error: MESSAGE` on
stderr and exits with status 2; any other failure prints the same way and exits with 1.
`--debug` anywhere on the command line, or `MAMPS_DEBUG=1`, shows the traceback instead.

The command runs under `mamps.configure_cpu()` (synchronous CPU dispatch, XLA's small loops
in one function); `MAMPS_SMALL_LOOP_BYTES=0` and `MAMPS_ASYNC_DISPATCH=1` keep JAX's and
XLA's defaults.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Callable, Sequence
from typing import Annotated, Any, Union

import tyro

DEBUG_ENV = "MAMPS_DEBUG"
"""Set to 1 to see the traceback of an error (as --debug does)."""


def main(argv: Sequence[str] | None = None) -> None:
    """Entry point of the `mamps` console script."""
    args = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in args or os.environ.get(DEBUG_ENV, "") not in ("", "0")
    args = [a for a in args if a != "--debug"]
    try:
        _configure()
        _run(args)
    except KeyboardInterrupt:
        if debug:
            raise
        print("mamps: interrupted", file=sys.stderr)
        raise SystemExit(130) from None
    except Exception as err:
        if debug:
            raise
        if isinstance(err, ValueError):
            status, message = 2, str(err)
        else:
            status, message = 1, f"{type(err).__name__}: {err} (--debug shows the traceback)"
        print(f"mamps: error: {message}", file=sys.stderr)
        raise SystemExit(status) from None


def _configure() -> None:
    """`mamps.configure_cpu()`, unless this process has computed already.

    `main` called from a program that has run JAX keeps that program's settings (they change
    speed only).
    """
    import mamps

    with contextlib.suppress(RuntimeError):
        mamps.configure_cpu()


def _run(args: list[str]) -> Any:
    """Parse `args` into one command's dataclass and run that command."""
    command = parse(args)
    return _commands(args)[type(command)][1](command)


def parse(args: Sequence[str]) -> Any:
    """The command's dataclass (`TrainCommand`, `EvaluateCommand`, ...) that `args` ask for."""
    choices = tuple(
        Annotated[cls, tyro.conf.subcommand(name, default=default)]
        for cls, (name, _, default) in _commands(args).items()
    )
    union: Any = Union[choices]  # noqa: UP007 - built at run time
    return tyro.cli(
        union,
        args=list(args),
        prog="mamps",
        description="Multi-agent model predictive shielding: train, evaluate, reproduce, "
        "compare, demo. "
        f"Add --debug (or set {DEBUG_ENV}=1) to see the traceback of an error.",
        config=(tyro.conf.OmitArgPrefixes, tyro.conf.OmitSubcommandPrefixes),
    )


def _commands(args: Sequence[str]) -> dict[type, tuple[str, Callable[[Any], Any], Any]]:
    """Each command's dataclass -> (name, function that runs it, defaults for `args`)."""
    from mamps.compare import CompareCommand, compare_command
    from mamps.demo import DemoCommand, demo
    from mamps.experiments import (
        EvaluateCommand,
        ReproduceCommand,
        evaluate_command,
        reproduce_command,
    )
    from mamps.maddpg.command import TrainCommand, train_command, train_default

    return {
        DemoCommand: ("demo", demo, DemoCommand()),
        EvaluateCommand: ("evaluate", evaluate_command, EvaluateCommand()),
        ReproduceCommand: ("reproduce", reproduce_command, ReproduceCommand()),
        CompareCommand: ("compare", compare_command, CompareCommand()),
        TrainCommand: ("train", train_command, train_default(args)),
    }
