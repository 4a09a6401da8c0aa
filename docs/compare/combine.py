"""One table and one plot of every comparison run under docs/compare/.

Each run's folder holds its compare.json, written by the `mamps compare` command named in
its compare.md.

Run from the repository root: `.venv/bin/python docs/compare/combine.py`; writes
docs/compare/compare.md and docs/compare/compare.png.
"""

from __future__ import annotations

import json
from pathlib import Path

from mamps.compare import plot
from mamps.experiments import markdown_table

HERE = Path(__file__).parent
ORDER = ("3a3o", "3a4o", "4a3o", "4a4o", "n64", "n256")
"""The runs' folders, in the order of the table (the CBF gain sweep, alpha/, stays apart)."""


def main() -> None:
    """Write compare.md and compare.png from the runs' folders."""
    rows, commands = [], []
    for name in ORDER:
        folder = HERE / name
        if not (folder / "compare.json").is_file():
            continue
        run = json.loads((folder / "compare.json").read_text())["rows"]
        # the large-N runs also hold a few 4A4O episodes, for decision times in one run
        rows += [r for r in run if not name.startswith("n") or r["agents"] > 4]
        made = (folder / "compare.md").read_text().split("Produced by `")[1].split("`")[0]
        commands.append(f"- {name}/: `{made}`")
    (HERE / "compare.md").write_text(
        "# MAMPS beside CBF-QP and ORCA: every run\n\n"
        + "\n".join(commands)
        + "\n\n"
        + markdown_table(rows)
    )
    plot(rows, HERE / "compare.png")


if __name__ == "__main__":
    main()
