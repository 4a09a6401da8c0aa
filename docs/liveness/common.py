"""What the liveness scripts share: the settings, a markdown table, a batch's outcome cells."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from mamps.episode import Episode, outcomes

SETTINGS = ((3, 3), (3, 4), (4, 3), (4, 4))
"""The paper's settings, (agents, obstacles)."""


def print_table(columns: list[str], rows: Iterable[str]) -> None:
    """A markdown table: the header of `columns`, then each row as it is computed."""
    print("| " + " | ".join(columns) + " |")
    print("|" + "---|" * len(columns))
    for row in rows:
        print(row, flush=True)


def outcome_cells(run: Episode) -> str:
    """`Pr(goal) | Pr(stuck) | Pr(safe) | certified | backup frac.` of a batch of episodes."""
    out = outcomes(run)
    return (
        f"{out.pr_goal:.3f} | {out.pr_stuck:.3f} | {out.pr_safe:.3f} "
        f"| {np.mean(run.steps.certified):.3f} | {out.intervention_rate:.3f}"
    )
