"""The field's safety filters beside the shield, behind the same call: CBF-QP and ORCA.

`filter(state, proposed) -> (actions, info)`, info with the `use_learned`, `certified` and
`iterations` that the episode program reads (`mamps.episode.shielded_step`), so every
filter runs in the one episode program, on the same start states, judged by the same swept
check. `make_filter` makes shields and filters by name: the one place the evaluation and the
commands turn a method name into what runs (shields alone: `mamps.shield.make_shield`).

Above the car world and the shield; below the evaluation and the commands.
"""

from __future__ import annotations

from typing import Any

from mamps.cars import CarWorld
from mamps.filters.cbf import DEFAULT_ALPHA, CBFFilter
from mamps.filters.common import FilterInfo
from mamps.filters.orca import OrcaFilter
from mamps.shield import METHODS as SHIELD_METHODS
from mamps.shield import make_shield
from mamps.system import MultiAgentSystem

FILTERS: tuple[str, ...] = ("cbf", "cbf-dec", "orca")
"""The other filters by name: the centralised and the decentralised CBF-QP, and ORCA."""
METHODS: tuple[str, ...] = SHIELD_METHODS + FILTERS
"""Every method by name: the shield's (`mamps.shield.METHODS`) and the other filters."""
QP_METHODS: tuple[str, ...] = ("cbf", "cbf-dec")
"""The methods that solve QPs (their infeasible fraction is a metric)."""


def make_filter(
    system: MultiAgentSystem,
    method: str | None,
    horizon: int | None = None,
    alpha: float = DEFAULT_ALPHA,
) -> Any:
    """The shield or filter of `system` for a method name (one of `METHODS`), None for None.

    Shield methods go to `mamps.shield.make_shield` (with `horizon`); "cbf", "cbf-dec" (with
    the class-K gain `alpha`) and "orca" need a `CarWorld` and ignore `horizon`.
    """
    if method is None or method in SHIELD_METHODS:
        return make_shield(system, method, horizon)
    if method not in FILTERS:
        raise ValueError(f"method={method!r} is unknown; choose one of {', '.join(METHODS)}.")
    if not isinstance(system, CarWorld):
        raise ValueError(f"method={method!r} filters a mamps CarWorld, not {system!r}.")
    if method == "orca":
        return OrcaFilter(system)
    return CBFFilter(system, decentralised=method == "cbf-dec", alpha=alpha)


__all__ = [
    "DEFAULT_ALPHA",
    "FILTERS",
    "METHODS",
    "QP_METHODS",
    "CBFFilter",
    "FilterInfo",
    "OrcaFilter",
    "make_filter",
]
