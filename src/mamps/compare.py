"""`mamps compare`: MAMPS beside the field's safety filters (CBF-QP, ORCA) on the same episodes.

Every method of a row group runs on the same paired episodes (the same start states and
policy randomness) through the one episode program and is judged by the same swept check
(`mamps.experiments.evaluate_setting`). The paper's settings run the policies of
`--policies`; `--large` adds the goal policy at larger N at the 4A4O density (N cars, N
obstacles, arena half-width sqrt(N)/2, 300 sqrt(N)/2 steps), where MAMPS shields with the
planned backup (the backup of docs/scale.md). Writes compare.json, compare.csv, compare.md
and compare.png (Pr(goal) against Pr(safe), one marker per method and setting).
"""

from __future__ import annotations

import dataclasses
import math
import shlex
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mamps.cars import CarWorld
from mamps.filters import DEFAULT_ALPHA, QP_METHODS
from mamps.outputs import output_folder


@dataclasses.dataclass(frozen=True)
class CompareCommand:
    """Compare MAMPS with CBF-QP and ORCA on paired episodes (table, JSON, CSV and plot).

    The default is a quick run (20 episodes per setting and policy, no larger N); the full
    comparison is `mamps compare --episodes 500 --large 64,256` (docs/filters.md).
    """

    settings: str = "3A3O,3A4O,4A3O,4A4O"
    """Comma-separated paper settings (e.g. 4A4O; empty: none, for --large alone)."""
    policies: str = "goal,maddpg-shielded,maddpg"
    """Comma-separated policies run in every setting."""
    methods: str = "none,mamps,cbf,cbf-dec,orca"
    """Comma-separated methods of the paper's settings."""
    episodes: int = 20
    """Paired episodes per setting and policy."""
    large: str = ""
    """Comma-separated N for the goal policy at the 4A4O density (e.g. 64,256; empty: none)."""
    large_methods: str = "none,mamps,cbf-dec,orca"
    """Methods at the larger N (the centralised cbf supports N <= 16)."""
    large_episodes: str = "8,4"
    """Paired episodes at each larger N: one number, or one per N of --large."""
    alphas: str = str(DEFAULT_ALPHA)
    """Comma-separated class-K gains of the CBF-QP filters (each gives its own rows)."""
    seed: int = 0
    """Seed of the start states."""
    out: Path = Path("compare")
    """Folder for compare.json, compare.csv, compare.md and compare.png."""
    force: bool = False
    """Replace a non-empty output folder."""


def large_world(n: int) -> CarWorld:
    """The goal policy's world at N cars: the 4A4O density, MAMPS with the planned backup."""
    half = math.sqrt(n) / 2
    return CarWorld(
        n_agents=n,
        n_obstacles=n,
        arena_half_width=max(1.0, half),
        episode_steps=round(300 * max(1.0, half)),
        backup_policy="planned",
    )


def paper_world(agents: int, obstacles: int, policy: str) -> CarWorld:
    """The world a policy is evaluated in: a shield-trained policy's own, else the default."""
    if policy == "maddpg-shielded":
        from mamps.maddpg.policy import shipped_world

        return shipped_world(agents, obstacles, shielded=True)
    return CarWorld(n_agents=agents, n_obstacles=obstacles)


def _names(flag: str, value: str) -> list[str]:
    names = [v.strip() for v in value.split(",") if v.strip()]
    if not names:
        raise ValueError(f"{flag} {value!r} names nothing.")
    return names


def _numbers(flag: str, value: str, kind: type) -> list[Any]:
    out = []
    for item in _names(flag, value) if value.strip() else []:
        try:
            number = kind(item)
        except ValueError:
            raise ValueError(f"{flag} {value!r}: {item!r} is not a number.") from None
        if not (math.isfinite(number) and number > 0):
            raise ValueError(f"{flag} {value!r}: {item!r} must be a finite number > 0.")
        out.append(number)
    return out


def plan(cmd: CompareCommand) -> list[tuple[CarWorld, str, tuple[str, ...], int]]:
    """(world, policy, methods, episodes) of each row group, every input checked first."""
    from mamps.experiments import parse_methods, parse_settings
    from mamps.named import POLICIES

    settings = parse_settings(cmd.settings) if cmd.settings.strip() else ()
    methods = parse_methods(cmd.methods)
    large_methods = parse_methods(cmd.large_methods)
    policies = _names("--policies", cmd.policies)
    bad = [p for p in policies if p not in POLICIES]
    if bad:
        raise ValueError(f"--policies: unknown policy {', '.join(bad)}; choose from {POLICIES}.")
    _numbers("--episodes", str(cmd.episodes), int)
    large = _numbers("--large", cmd.large, int)
    counts = _numbers("--large-episodes", cmd.large_episodes, int)
    if large and len(counts) == 1:
        counts *= len(large)
    if large and len(counts) != len(large):
        raise ValueError(
            f"--large-episodes {cmd.large_episodes!r}: give one number or one per N of "
            f"--large {cmd.large!r}."
        )
    groups = [
        (paper_world(a, o, p), p, methods, cmd.episodes) for a, o in settings for p in policies
    ]
    groups += [
        (large_world(n), "goal", large_methods, e) for n, e in zip(large, counts, strict=False)
    ]
    return groups


def compare_command(cmd: CompareCommand) -> Path:
    """Run `mamps compare` (see `CompareCommand`) into `cmd.out`; returns the folder."""
    from mamps.experiments import evaluate_setting, markdown_table, write_csv, write_json

    groups = plan(cmd)
    alphas = _numbers("--alphas", cmd.alphas, float)
    if not alphas:
        raise ValueError(f"--alphas {cmd.alphas!r} names nothing.")
    out = Path(cmd.out)
    output_folder(out, cmd.force)
    rows: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    for world, policy, methods, episodes in groups:
        plain = tuple(m for m in methods if m not in QP_METHODS)
        qp = tuple(m for m in methods if m in QP_METHODS)
        runs = [(plain, DEFAULT_ALPHA)] if plain else []
        runs += [(qp, alpha) for alpha in alphas] if qp else []
        for names, alpha in runs:
            summary, _, _ = evaluate_setting(world, policy, names, episodes, cmd.seed, alpha=alpha)
            rows += summary
            print(markdown_table(summary), end="", flush=True)
    seconds = time.perf_counter() - t0
    write_json(out / "compare.json", rows)
    write_csv(out / "compare.csv", rows)
    table = markdown_table(rows)
    (out / "compare.md").write_text(
        f"# MAMPS beside CBF-QP and ORCA (seed {cmd.seed})\n\n"
        f"Produced by `{command_line(cmd)}` in {seconds:.0f} s.\n\n" + table
    )
    plot(rows, out / "compare.png")
    print(f"results in {out}/")
    return out


def command_line(cmd: CompareCommand) -> str:
    """The `mamps compare` command that reproduces `cmd`'s rows (flags off their default)."""
    parts = ["mamps compare"]
    default = CompareCommand()
    for field in dataclasses.fields(CompareCommand):
        if field.name in ("out", "force"):
            continue
        value = getattr(cmd, field.name)
        if value != getattr(default, field.name):
            parts.append(f"--{field.name.replace('_', '-')} {shlex.quote(str(value))}")
    return " ".join(parts)


def row_setting(row: dict[str, Any]) -> str:
    """A row's setting, "4A4O" (with the backup MAMPS used where it is not the default)."""
    return f"{row['agents']}A{row['obstacles']}O"


def plot(rows: Sequence[dict[str, Any]], path: Path) -> Path:
    """Pr(goal) against Pr(safe): one panel per policy, one marker per method and setting."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    policies = list(dict.fromkeys(r["policy"] for r in rows))
    settings = list(dict.fromkeys(row_setting(r) for r in rows))
    methods = list(dict.fromkeys(_method_label(r) for r in rows))
    markers = "osD^vP*Xhp<>"
    colours = plt.get_cmap("tab10")
    fig, axes = plt.subplots(1, len(policies), figsize=(4.6 * len(policies), 4.4), squeeze=False)
    for ax, policy in zip(axes[0], policies, strict=True):
        for r in (r for r in rows if r["policy"] == policy):
            ax.scatter(
                r["pr_safe"],
                r["pr_goal"],
                marker=markers[settings.index(row_setting(r)) % len(markers)],
                color=colours(methods.index(_method_label(r)) % 10),
                s=46,
                alpha=0.85,
            )
        ax.set_title(f"policy: {policy}")
        ax.set_xlabel("Pr(safe), swept")
        ax.set_xlim(-0.02, 1.02)
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("Pr(goal)")
    handles = [
        plt.Line2D([], [], color=colours(k % 10), marker="o", ls="", label=m)
        for k, m in enumerate(methods)
    ]
    handles += [
        plt.Line2D([], [], color="grey", marker=markers[k % len(markers)], ls="", label=s)
        for k, s in enumerate(settings)
    ]
    fig.legend(handles=handles, loc="center right", fontsize=8)
    fig.tight_layout(rect=(0, 0, 0.86, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _method_label(row: dict[str, Any]) -> str:
    if row["method"] in QP_METHODS:
        return f"{row['method']} (alpha {row['alpha']:g})"
    if row["method"] == "none":
        return "none"
    return f"{row['method']} ({row['backup']})" if row["method"] == "mamps" else row["method"]
