"""`mamps demo`: the main job of `make demo`, a small run of the paper's experiment."""

from __future__ import annotations

from pathlib import Path

DEMO_EPISODES = 16
"""Paired episodes per setting in the demo (the full experiment uses 500)."""


def demo(out: Path = Path("demo-out"), episodes: int = DEMO_EPISODES, seed: int = 0) -> Path:
    """Run `mamps reproduce` on a few episodes into the demo's own folder and say where.

    The folder belongs to the demo and is replaced on every run; `mamps reproduce` itself
    never overwrites a folder without `--force`.

    Args:
        out: The demo's output folder.
        episodes: Paired episodes per setting.
        seed: Seed of the start states.
    """
    from mamps.experiments import reproduce_command

    marker = out / ".mamps-demo"
    if out.exists() and any(out.iterdir()) and not marker.exists():
        raise SystemExit(f"{out} exists and was not written by the demo; pass another --out.")
    result = reproduce_command(episodes=episodes, out=out, seed=seed, force=True)
    marker.touch()
    print(f"demo finished: table in {out / 'results.md'}, figures and GIFs in {out}/")
    return result
