"""MAMPS decision time from 4 to 4,096 cars: the broad phase against the dense test, per backup.

Run: `.venv/bin/python benchmarks/scale.py [--sizes 4 64 256 1024 4096] [--calls 30]`.

Worlds at the paper's 4A4O density: N agents and M = N obstacles in [-w, w]^2 with
w = sqrt(N) / 2 (the paper's arena at N = 4). States are mid-episode: from random starts the
`goal` policy (mamps.baselines) drives under MAMPS with the planned backup, and the states of
steps 30, 35, ..., 70 are kept with the policy's proposals (cars then move at varied speeds
among cars the shield has stopped). Each row times batch-1 decisions of
`jax.jit(Shield(world, "mamps"))` with JAX's CPU async dispatch off (median and p99 over
`--calls` calls cycling through the states), on the same states:

- planned, broad phase: `CarWorld(backup_policy="planned", broad_phase="on")`, the backup
  that scales (mamps.cars.backups.Planned, mamps.cars.broad_phase);
- brake, broad phase: the paper's backup, `backup_policy="brake"`;
- planned, dense and brake, dense: the same worlds with `broad_phase="off"` (every pair at
  every rollout step), as the ratios' reference, up to `--dense-max` agents;
- swerve, dense (its rollouts depend on the other cars: no broad phase), up to
  `--swerve-max` agents.

The decisions of each backup's two rows are compared on every state (they must be equal). A
log-log plot of decision time against N is written to `--plot` (docs/scale.png).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from pathlib import Path

import jax
import numpy as np

import mamps
from mamps import CarState, CarWorld, Shield
from mamps.baselines import goal_policy
from mamps.evaluate import decision_latency

FIELDS = ("use_learned", "recoverable", "certified", "iterations")


def scale_world(n: int, backup: str, broad_phase: str) -> CarWorld:
    """N agents and N obstacles at the paper's 4A4O density."""
    return CarWorld(
        n_agents=n,
        n_obstacles=n,
        arena_half_width=max(1.0, math.sqrt(n) / 2),
        backup_policy=backup,  # type: ignore[arg-type]
        broad_phase=broad_phase,  # type: ignore[arg-type]
    )


def mid_episode_states(world: CarWorld, episodes: int) -> tuple[CarState, jax.Array]:
    """(states, proposals) of steps 30, 35, .., 70 of `goal` episodes under MAMPS."""
    shield, policy = Shield(world, "mamps"), goal_policy(world)

    def episode(key: jax.Array) -> tuple[CarState, jax.Array]:
        def body(s: CarState, k: jax.Array) -> tuple[CarState, tuple[CarState, jax.Array]]:
            proposed = policy(s, k)
            actions, _ = shield(s, proposed)
            return world.step(s, actions), (s, proposed)

        keys = jax.random.split(key, 71)
        return jax.lax.scan(body, world.reset(keys[0]), keys[1:])[1]

    keys = jax.random.split(jax.random.key(0), episodes)
    out = jax.jit(jax.vmap(episode))(keys)
    return jax.tree.map(lambda x: x[:, 30::5].reshape(-1, *x.shape[2:]), out)


def decide_all(world: CarWorld, states: CarState, proposed: jax.Array) -> dict[str, np.ndarray]:
    decide = jax.jit(Shield(world, "mamps"))
    infos = [
        decide(*jax.tree.map(lambda a, i=i: a[i], (states, proposed)))[1]
        for i in range(len(proposed))
    ]
    return {f: np.stack([np.asarray(getattr(i, f)) for i in infos]) for f in FIELDS}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[4, 64, 256, 1024, 4096])
    parser.add_argument("--calls", type=int, default=30, help="timed calls per row")
    parser.add_argument("--dense-max", type=int, default=1024, help="largest N for the dense rows")
    parser.add_argument("--swerve-max", type=int, default=64, help="largest N for swerve")
    parser.add_argument("--plot", type=Path, default=Path("docs/scale.png"))
    parser.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = parser.parse_args()
    mamps.configure_cpu()

    rows: list[dict] = []
    print(f"{'N':>5} {'path':<22} {'median ms':>10} {'p99 ms':>9} {'checks':>7} {'vs dense':>9}")
    for n in args.sizes:
        planned = scale_world(n, "planned", "on")
        episodes = 1 if n >= 256 else 4
        t0 = time.perf_counter()
        states, proposed = mid_episode_states(planned, episodes)
        made = time.perf_counter() - t0
        stateless = dataclasses.replace(states, steer=None)  # the brake keeps no memory
        speeds = np.asarray(states.speeds)
        print(
            f"# N={n}: {len(proposed)} states in {made:.0f} s; speeds median "
            f"{np.median(speeds):.2f}, p90 {np.quantile(speeds, 0.9):.2f}, max {speeds.max():.2f}"
        )
        paths = []
        for backup, backup_states in (("planned", states), ("brake", stateless)):
            fast = scale_world(n, backup, "on")
            paths.append((f"{backup}, broad phase", fast, backup_states))
            if n <= args.dense_max:
                dense = dataclasses.replace(fast, broad_phase="off")
                paths.append((f"{backup}, dense", dense, backup_states))
        if n <= args.swerve_max:
            paths.append(("swerve, dense", scale_world(n, "swerve", "off"), stateless))
        decided: dict[str, dict[str, np.ndarray]] = {}
        for name, world, on in paths:
            infos = decided[name] = decide_all(world, on, proposed)
            backup, path = name.split(", ")
            if path == "dense" and f"{backup}, broad phase" in decided:
                for f in FIELDS:
                    if not np.array_equal(infos[f], decided[f"{backup}, broad phase"][f]):
                        raise SystemExit(
                            f"N={n}: the {backup} broad phase's {f} differs from dense"
                        )
            slow = path == "dense" and n > 64
            calls = max(3, args.calls // 10) if slow else args.calls
            median, p99 = decision_latency(Shield(world, "mamps"), on, proposed, calls)
            rows.append(
                {
                    "n": n,
                    "path": name,
                    "median_ms": median / 1e3,
                    "p99_ms": p99 / 1e3,
                    "checks": float(infos["iterations"].mean()),
                    "backup_fraction": float(1 - infos["use_learned"].mean()),
                }
            )
        here = {r["path"]: r for r in rows if r["n"] == n}
        for name, row in here.items():
            backup, path = name.split(", ")
            if path == "broad phase" and f"{backup}, dense" in here:
                row["speedup_vs_dense"] = here[f"{backup}, dense"]["median_ms"] / row["median_ms"]
            ratio = f"{row['speedup_vs_dense']:.1f}x" if "speedup_vs_dense" in row else ""
            print(
                f"{n:>5} {name:<22} {row['median_ms']:>10.3f} {row['p99_ms']:>9.3f} "
                f"{row['checks']:>7.2f} {ratio:>9}"
            )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    plot(rows, args.plot)


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 4))
    for name in (
        "planned, broad phase",
        "planned, dense",
        "brake, broad phase",
        "brake, dense",
        "swerve, dense",
    ):
        pts = [(r["n"], r["median_ms"]) for r in rows if r["path"] == name]
        if pts:
            ax.loglog(*zip(*pts, strict=True), "o-", label=name)
    ax.axhline(25, color="grey", lw=0.8, ls=":", label="25 ms control period")
    ax.set_xlabel("agents N (M = N obstacles, 4A4O density)")
    ax.set_ylabel("median MAMPS decision (ms, batch 1)")
    ax.legend()
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
