"""`mamps demo`: the main job of `make demo`, a small run of the paper's experiment."""

from __future__ import annotations

import dataclasses
from pathlib import Path

DEMO_EPISODES = 16
"""Paired episodes per setting in the demo (the full experiment uses 500)."""
MARKER = ".mamps-demo"
"""The file that marks a folder as the demo's own, replaced on every run."""


@dataclasses.dataclass(frozen=True)
class DemoCommand:
    """Run `mamps reproduce` on a few episodes into the demo's own folder and say where.

    The folder belongs to the demo and is replaced on every run; any other non-empty folder
    needs --force, as everywhere in mamps.
    """

    out: Path = Path("demo-out")
    """The demo's output folder."""
    episodes: int = DEMO_EPISODES
    """Paired episodes per setting."""
    seed: int = 0
    """Seed of the start states."""
    force: bool = False
    """Replace --out even if the demo did not write it."""


def demo(cmd: DemoCommand) -> Path:
    """Run `mamps demo` (see `DemoCommand`); returns the folder."""
    from mamps.experiments import ReproduceCommand, reproduce_command

    out = Path(cmd.out)
    force = cmd.force or (out / MARKER).exists()
    reproduce_command(ReproduceCommand(episodes=cmd.episodes, out=out, seed=cmd.seed, force=force))
    (out / MARKER).touch()
    print(f"demo finished: table in {out / 'results.md'}, figures and GIFs in {out}/")
    return out
