"""What the liveness scripts share: settings, arguments, a table, a batch's outcome cells."""

from __future__ import annotations

import argparse
from collections.abc import Iterable

import numpy as np

from mamps.episode import Episode, outcomes

SETTINGS = ((3, 3), (3, 4), (4, 3), (4, 4))
"""The paper's settings, (agents, obstacles)."""


def arguments(doc: str, seed: bool = True) -> argparse.ArgumentParser:
    """A parser described by `doc`'s first line, with `--episodes` (200) and `--seed` (7)."""
    parser = argparse.ArgumentParser(description=doc.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=200)
    if seed:
        parser.add_argument("--seed", type=int, default=7)
    return parser


def print_table(columns: list[str], rows: Iterable[str]) -> None:
    """A markdown table: the header of `columns`, then each row as it is computed."""
    print("| " + " | ".join(columns) + " |")
    print("|" + "---|" * len(columns))
    for row in rows:
        print(row, flush=True)


def outcome_cells(run: Episode) -> str:
    """`Pr(goal) | Pr(stuck) | Pr(safe) | certified | backup frac.` of a batch of episodes."""
    out = outcomes(run)
    # NumPy's float64 means, as every table here (jnp's float32 means round differently at
    # a count like 746 of 800, 0.9325)
    pr = [np.mean(np.asarray(x)) for x in (out.reached, out.stuck, out.safe, run.steps.certified)]
    backup = np.mean(np.asarray(out.backup_steps)) / out.n_steps
    return f"{pr[0]:.3f} | {pr[1]:.3f} | {pr[2]:.3f} | {pr[3]:.3f} | {backup:.3f}"
