"""`mamps evaluate` and `mamps reproduce`: the paper's Section IV from the command line."""

from __future__ import annotations

import csv
import dataclasses
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mamps.cars import BackupName, CarState, CarWorld
from mamps.episode import Episode, episode_keys, run_episodes
from mamps.evaluate import LATENCY_SAMPLES, decision_latency, episode_rows, summarize
from mamps.named import make_policy, make_shield
from mamps.shield import METHODS

SETTINGS = ((3, 3), (3, 4), (4, 3), (4, 4))
"""The paper's settings: (agents, obstacles)."""
PAPER_METHODS = ("none", "naive", "mamps", "exact")


def parse_methods(methods: str | Sequence[str]) -> tuple[str, ...]:
    """Methods from 'none,naive' or a sequence; each validated."""
    names = methods.split(",") if isinstance(methods, str) else list(methods)
    names = [m.strip() for m in names if m.strip()]
    bad = [m for m in names if m not in METHODS]
    if bad or not names:
        raise ValueError(f"methods={methods!r}: unknown {bad}; choose from {', '.join(METHODS)}.")
    return tuple(names)


def evaluate_setting(
    world: CarWorld,
    policy_name: str,
    methods: Sequence[str],
    episodes: int,
    seed: int,
    horizon: int | None = None,
    latency: bool = True,
) -> tuple[list[dict[str, Any]], list[dict[str, Any]], dict[str, Episode]]:
    """Evaluate one setting and policy under several methods on the same paired episodes.

    Returns the summary rows (the JSON schema), the per-episode rows and the episodes.
    """
    if episodes < 1:
        raise ValueError(f"episodes={episodes} must be >= 1.")
    policy = make_policy(policy_name, world)
    keys = episode_keys(seed, episodes)
    summary: list[dict[str, Any]] = []
    per_episode: list[dict[str, Any]] = []
    runs: dict[str, Episode] = {}
    for method in methods:
        shield = make_shield(world, method, horizon)
        run = run_episodes(world, policy, shield, keys)
        rows = episode_rows(run)
        stats = summarize(rows)
        lat = _latency(world, policy, shield, run) if latency else (float("nan"),) * 2
        head = {
            "agents": world.n_agents,
            "obstacles": world.n_obstacles,
            "policy": policy_name,
            "method": method,
            "backup": world.backup_policy,
            "trained_shield": _trained_shield(policy_name, world),
            "seed": seed,
        }
        summary.append({**head, **stats, "latency_us_median": lat[0], "latency_us_p99": lat[1]})
        per_episode.extend({**head, **row} for row in rows)
        runs[method] = run
    return summary, per_episode, runs


def _trained_shield(policy_name: str, world: CarWorld) -> str | None:
    """The shield a MADDPG policy was trained under ("none", "mamps", ...); None if scripted."""
    from mamps.maddpg.checkpoint import read_header
    from mamps.maddpg.policy import shipped_policy_path
    from mamps.named import policy_file

    path = policy_file(policy_name)
    if path is None and policy_name in ("maddpg", "maddpg-shielded"):
        shielded = policy_name == "maddpg-shielded"
        path = shipped_policy_path(world.n_agents, world.n_obstacles, shielded)
    if path is None:
        return None
    return str(read_header(path)[0].train_config().shield)


def _latency(world: CarWorld, policy: Any, shield: Any, run: Episode) -> tuple[float, float]:
    """Time batch-1 decisions on states visited by the run (spread over episodes and steps)."""
    agents = np.concatenate([run.start.agents[:, None], run.steps.agents], axis=1)
    e_count, t_count = agents.shape[:2]
    rng = np.random.default_rng(0)
    e = rng.integers(0, e_count, LATENCY_SAMPLES)
    t = rng.integers(0, t_count - 1, LATENCY_SAMPLES)
    states = CarState(
        agents=jnp.asarray(agents[e, t]),
        goals=jnp.asarray(run.start.goals[e]),
        obstacles=jnp.asarray(run.start.obstacles[e]),
        t=jnp.asarray(t, jnp.int32),
        invalid_action=jnp.zeros((LATENCY_SAMPLES, world.n_agents), bool),
    )
    keys = jax.random.split(jax.random.key(1), LATENCY_SAMPLES)
    proposed = jax.jit(jax.vmap(policy))(states, keys)
    return decision_latency(shield, states, proposed)


def write_trajectories(path: Path, world: CarWorld, run: Episode, method: str, policy: str) -> Path:
    """Write one method's episodes as an .npz (positions, speeds, headings, actions, ...).

    The file also names the method, the policy and the shield's backup (`world.backup_policy`).
    """
    agents = np.concatenate([run.start.agents[:, None], run.steps.agents], axis=1)
    np.savez_compressed(
        path,
        positions=agents[..., :2],
        speeds=agents[..., 2],
        headings=agents[..., 3],
        goals=run.start.goals,
        obstacles=run.start.obstacles,
        actions=run.steps.actions,
        use_learned=run.steps.use_learned,
        method=np.asarray(method),
        policy=np.asarray(policy),
        backup=np.asarray(world.backup_policy),
        robot_radius=np.asarray(world.robot_radius),
        obstacle_radius=np.asarray(world.obstacle_radius),
        dt=np.asarray(world.dt),
    )
    return path


def write_json(path: Path, rows: Sequence[dict[str, Any]]) -> None:
    """The `{"rows": [...]}` results file."""
    path.write_text(json.dumps({"rows": list(rows)}, indent=2) + "\n")


def write_csv(path: Path, rows: Sequence[dict[str, Any]]) -> None:
    """Per-episode rows as CSV."""
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def markdown_table(rows: Sequence[dict[str, Any]]) -> str:
    """The results table: one line per (setting, policy, method).

    Steps to goal is the mean over the agent-episodes that reached the goal ("nan" if none).
    """
    lines = [
        "| setting | policy | method | Pr(safe) [95% CI] | Pr(safe), sampled | Pr(goal) [95% CI]"
        " | Pr(stuck) [95% CI] | steps to goal | mean return | backup frac. | checks/step"
        " | certified | latency median / p99 (us) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['agents']}A{r['obstacles']}O | {r['policy']} | {_method_cell(r)} "
            f"| {_with_ci(r, 'pr_safe')} | {r['pr_safe_sampled']:.3f} | {_with_ci(r, 'pr_goal')} "
            f"| {_with_ci(r, 'pr_stuck')} | {r['mean_steps_to_goal']:.1f} "
            f"| {r['mean_return']:.1f} | {r['backup_fraction']:.3f} | {r['mean_iterations']:.2f} "
            f"| {r['certified_fraction']:.3f} "
            f"| {r['latency_us_median']:.0f} / {r['latency_us_p99']:.0f} |"
        )
    return "\n".join(lines) + "\n"


def _method_cell(row: dict[str, Any]) -> str:
    """The method, with the backup it shields with ("mamps (swerve)"; "none" has none)."""
    if row["method"] == "none" or "backup" not in row:
        return str(row["method"])
    return f"{row['method']} ({row['backup']})"


def _with_ci(row: dict[str, Any], name: str) -> str:
    lo, hi = row[name + "_ci"]
    return f"{row[name]:.3f} [{lo:.3f}, {hi:.3f}]"


def _refuse_existing(paths: Sequence[Path | None], force: bool) -> None:
    existing = [str(p) for p in paths if p is not None and p.exists()]
    if existing and not force:
        raise SystemExit(f"refusing to overwrite {', '.join(existing)}; pass --force to replace.")


def evaluate_command(
    agents: int | None = None,
    obstacles: int | None = None,
    policy: str = "maddpg",
    methods: str = "none,naive,mamps",
    episodes: int = 500,
    seed: int = 0,
    horizon: int | None = None,
    json: Path | None = None,
    csv: Path | None = None,
    save_trajectories: Path | None = None,
    force: bool = False,
    backup: BackupName | None = None,
) -> list[dict[str, Any]]:
    """Evaluate a policy under shields on paired episodes and print the metrics table.

    Args:
        agents: Number of agents N (default 3, or the checkpoint's).
        obstacles: Number of obstacles M (default 3, or the checkpoint's).
        policy: maddpg (shipped checkpoint), random, adversarial, nan, goal, or a checkpoint
            (.eqx) or training run folder (its best_policy.eqx), evaluated in its own world.
        methods: Comma-separated shield methods: none, naive, mamps, exact.
        episodes: Number of paired episodes (the same start states for every method).
        seed: Seed of the start states and of the policy's randomness.
        horizon: Recoverability check length in states (default: the world's stopping horizon).
        json: Write the summary rows here.
        csv: Write the per-episode rows here.
        save_trajectories: Write the episodes here (.npz; suffixed by method when several).
        force: Overwrite existing output files.
        backup: The shields' backup policy, "swerve" or "brake" (the paper's); default the
            policy's own world's (a checkpoint's, or the library default "swerve").
    """
    names = parse_methods(methods)
    traj_paths = _trajectory_paths(save_trajectories, names)
    _refuse_existing([json, csv, *traj_paths.values()], force)
    world = _evaluation_world(policy, agents, obstacles)
    if backup is not None:
        world = dataclasses.replace(world, backup_policy=backup)
    summary, per_episode, runs = evaluate_setting(world, policy, names, episodes, seed, horizon)
    print(markdown_table(summary), end="")
    if json is not None:
        write_json(json, summary)
    if csv is not None:
        write_csv(csv, per_episode)
    for method, path in traj_paths.items():
        write_trajectories(path, world, runs[method], method, policy)
    return summary


def _evaluation_world(policy: str, agents: int | None, obstacles: int | None) -> CarWorld:
    """The default world for a named policy; a checkpoint's own world for a file.

    `maddpg-shielded` runs in the world its shipped checkpoint was trained in (its backup).
    """
    from mamps.maddpg.checkpoint import read_header
    from mamps.named import policy_file

    path = policy_file(policy)
    if path is None:
        n = 3 if agents is None else agents
        m = 3 if obstacles is None else obstacles
        if policy == "maddpg-shielded":
            from mamps.maddpg.policy import shipped_world

            return shipped_world(n, m, shielded=True)
        return CarWorld(n_agents=n, n_obstacles=m)
    world = read_header(path)[0].world_config()
    for flag, given, have in (
        ("--agents", agents, world.n_agents),
        ("--obstacles", obstacles, world.n_obstacles),
    ):
        if given is not None and given != have:
            raise ValueError(f"{flag} {given} contradicts {path}, trained with {have}.")
    return world


def _trajectory_paths(path: Path | None, methods: Sequence[str]) -> dict[str, Path]:
    if path is None:
        return {}
    if len(methods) == 1:
        return {methods[0]: path}
    stem = path.name[:-4] if path.name.endswith(".npz") else path.name
    return {m: path.with_name(f"{stem}_{m}.npz") for m in methods}


LIVENESS_ARMS: tuple[tuple[str, BackupName, tuple[str, ...]], ...] = (
    ("maddpg", "swerve", ("mamps",)),
    ("maddpg-shielded", "swerve", ("none", "mamps")),
)
"""The rows beyond the paper's, per setting: (policy, backup, methods). The paper's policy
under MAMPS with the swerve backup; the shield-trained policy under MAMPS and unshielded."""


def reproduce_command(
    episodes: int = 500,
    out: Path = Path("results"),
    seed: int = 0,
    methods: str = ",".join(PAPER_METHODS),
    force: bool = False,
    liveness: bool = True,
) -> Path:
    """Run the paper's experiment: four settings x methods with the shipped MADDPG policies.

    The paper's rows use its straight braking backup ("brake"). With `liveness`, each setting
    also gets the rows of `LIVENESS_ARMS`: the paper's policy under MAMPS with the swerve
    backup, and the shipped shield-trained policy under MAMPS and without a shield.

    Args:
        episodes: Paired episodes per setting.
        out: Folder for results.json, results.md, episodes.csv, figures and GIFs.
        seed: Seed of the start states.
        methods: Comma-separated methods of the paper's rows (default: none, naive, mamps,
            exact).
        force: Replace a non-empty output folder.
        liveness: Add the swerve-backup and shield-trained rows.
    """
    from tqdm import tqdm

    from mamps import figures

    names = parse_methods(methods)
    if out.exists() and any(out.iterdir()) and not force:
        raise SystemExit(f"refusing to overwrite the non-empty folder {out}; pass --force.")
    out.mkdir(parents=True, exist_ok=True)
    arms: list[tuple[str, BackupName, tuple[str, ...]]] = [("maddpg", "brake", names)]
    arms += LIVENESS_ARMS if liveness else ()
    summary: list[dict[str, Any]] = []
    per_episode: list[dict[str, Any]] = []
    last_runs: dict[str, tuple[CarWorld, Episode]] = {}
    t0 = time.perf_counter()
    bar = tqdm(SETTINGS, desc="settings", unit="setting")
    for agents, obstacles in bar:
        bar.set_postfix_str(f"{agents}A{obstacles}O")
        for policy, backup, arm_methods in arms:
            world = CarWorld(n_agents=agents, n_obstacles=obstacles, backup_policy=backup)
            rows, eps, runs = evaluate_setting(world, policy, arm_methods, episodes, seed)
            summary += rows
            per_episode += eps
            for row in rows:
                last_runs[figures.row_label(row)] = (world, runs[row["method"]])
    table = markdown_table(summary)
    print(table, end="")
    write_json(out / "results.json", summary)
    write_csv(out / "episodes.csv", per_episode)
    command = f"mamps reproduce --episodes {episodes} --seed {seed}"
    if not liveness:
        command += " --no-liveness"
    (out / "results.md").write_text(
        f"# Results ({episodes} paired episodes per setting, seed {seed})\n\n"
        f"Produced by `{command}` in {time.perf_counter() - t0:.0f} s.\n\n" + table
    )
    figures.fig4(summary, out / "fig4_safety_goal.png")
    figures.fig3(out / "fig3_training_curves.png")
    figures.fig2(out / "fig2_naive_vs_mamps.png")
    for label, (world, run) in last_runs.items():
        figures.episode_gif_from_run(
            world,
            run,
            0,
            out / f"episode_4a4o_{figures.file_label(label)}.gif",
            title=f"4A4O, {label}",
        )
    print(f"results in {out}/")
    return out
