"""What the liveness scripts share: the settings, their arguments and a markdown table."""

from __future__ import annotations

import argparse
from collections.abc import Iterable

SETTINGS = ((3, 3), (3, 4), (4, 3), (4, 4))
"""The paper's settings, (agents, obstacles)."""


def arguments(doc: str) -> argparse.ArgumentParser:
    """A parser described by `doc`'s first line, with `--episodes` (200) and `--seed` (7)."""
    parser = argparse.ArgumentParser(description=doc.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--seed", type=int, default=7)
    return parser


def print_table(columns: list[str], rows: Iterable[str]) -> None:
    """A markdown table: the header of `columns`, then each row as it is computed."""
    print("| " + " | ".join(columns) + " |")
    print("|" + "---|" * len(columns))
    for row in rows:
        print(row, flush=True)
