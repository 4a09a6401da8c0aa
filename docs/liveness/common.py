"""What the liveness scripts share: a batch of episodes' outcomes as a markdown row's cells."""

from __future__ import annotations

import numpy as np

from mamps.episode import Episode, outcomes


def outcome_cells(run: Episode) -> str:
    """`Pr(goal) | Pr(stuck) | Pr(safe) | certified | backup frac.` of a batch of episodes."""
    out = outcomes(run)
    return (
        f"{out.pr_goal:.3f} | {out.pr_stuck:.3f} | {out.pr_safe:.3f} "
        f"| {np.mean(run.steps.certified):.3f} | {out.intervention_rate:.3f}"
    )
