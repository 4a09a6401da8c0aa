"""Figure: the `default` and `paper` presets on 3A3O, against env steps and CPU time.

Run from the repository root with two run folders, e.g. the stored ones:
`.venv/bin/python docs/training/compare_presets.py docs/training/3a3o docs/training/3a3o_paper`.
"""

from __future__ import annotations

import sys
from pathlib import Path

from mamps.maddpg.plot import plot_curves

HERE = Path(__file__).parent


def main(default_run: Path, paper_run: Path) -> None:
    """Write presets_steps.png and presets_cpu.png next to this script."""
    runs = [("default", default_run / "metrics.csv"), ("paper", paper_run / "metrics.csv")]
    for x, name in (("env_steps", "presets_steps.png"), ("cpu_s", "presets_cpu.png")):
        plot_curves(runs, HERE / name, title="3 agents, 3 obstacles: default vs paper preset", x=x)
        print(HERE / name)


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]))
