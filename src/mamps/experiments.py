"""`mamps evaluate` and `mamps reproduce`: the paper's Section IV from the command line."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from mamps.cars import BackupName, CarState, CarWorld
from mamps.disturbances import DisturbanceMode, make_disturbance
from mamps.episode import Episode, episode_keys
from mamps.evaluate import LATENCY_SAMPLES, decision_latency, evaluate_episodes
from mamps.filters import DEFAULT_ALPHA, FILTERS, METHODS, QP_METHODS, make_filter
from mamps.named import SETTINGS, cached_policy
from mamps.options import WORLD_FLAGS, WorldFlags, build_world, flag_message
from mamps.outputs import output_files, output_folder
from mamps.shield import METHODS as SHIELD_METHODS

SETTING_SIZE = ("n_agents", "n_obstacles")
SETTING_EXTENT = ("arena_half_width", "episode_steps")
"""A setting's size, and what a local policy's file world takes from the default world when
it runs in a setting of another size."""


def _hint(default: str) -> Any:
    """`tyro.conf.arg` that shows `default` as a flag's default."""
    return tyro.conf.arg(help_behavior_hint=f"(default: {default})")


@dataclasses.dataclass(frozen=True)
class EvaluateCommand:
    """Evaluate a policy under shields on paired episodes and print the metrics table.

    The policy is a shipped one (maddpg: trained without a shield, the paper's recipe;
    maddpg-shielded: trained under MAMPS), a scripted one (see `mamps.baselines`), or a
    checkpoint (.eqx) or training run folder (its best_policy.eqx), evaluated in the world it
    was trained in. A local (PPO) policy's file runs at any size: with --agents or
    --obstacles naming another size than its training world's, the arena and the episode
    length are the default world's (as for the named policy local) unless flagged.
    """

    agents: Annotated[int | None, _hint("3, or the checkpoint's")] = None
    """Number of agents N."""
    obstacles: Annotated[int | None, _hint("3, or the checkpoint's")] = None
    """Number of obstacles M."""
    world: WorldFlags = WorldFlags()
    policy: str = "maddpg"
    """A name (maddpg, maddpg-shielded, random, adversarial, nan, goal), a .eqx or a run folder.
    "local" is the shared local policy (docs/local_policy.md), for any N."""
    methods: str = "none,naive,mamps"
    """Comma-separated methods: the shield's none, naive, mamps, exact; the other filters
    cbf (centralised CBF-QP), cbf-dec (decentralised CBF-QP) and orca (docs/filters.md)."""
    episodes: int = 500
    """Number of paired episodes (the same start states for every method)."""
    seed: int = 0
    """Seed of the start states and of the policy's randomness."""
    horizon: Annotated[int | None, _hint("the world's stopping horizon")] = None
    """Recoverability check length in states."""
    json: Path | None = None
    """Write the summary rows here."""
    csv: Path | None = None
    """Write the per-episode rows here."""
    disturbance: float = 0.0
    """D: on each step a car may slip by up to D times the distance it travels (0: the exact
    world)."""
    disturbance_mode: DisturbanceMode = "random"
    """How the slips are drawn: uniform in each car's disc, or each car pushed the full bound
    towards its nearest robot or obstacle."""
    shield_disturbance: Annotated[float | None, _hint("--disturbance")] = None
    """D2, the disturbance bound the shields assume (a shield certifies what is recoverable
    for every slip up to it)."""
    save_trajectories: Path | None = None
    """Write the episodes here (.npz; suffixed by method when several)."""
    force: bool = False
    """Overwrite existing output files."""


@dataclasses.dataclass(frozen=True)
class ReproduceCommand:
    """Run the paper's experiment: four settings x methods with the shipped MADDPG policies.

    The paper's rows use its straight braking backup ("brake"). With --liveness, each setting
    also gets the rows of `LIVENESS_ARMS`: the paper's policy under MAMPS with the swerve
    backup, and the shipped shield-trained policy under MAMPS and without a shield.
    """

    episodes: int = 500
    """Paired episodes per setting."""
    out: Path = Path("results")
    """Folder for results.json, results.md, episodes.csv, figures and GIFs."""
    seed: int = 0
    """Seed of the start states."""
    methods: str = ",".join(SHIELD_METHODS)
    """Comma-separated methods of the paper's rows."""
    force: bool = False
    """Replace a non-empty output folder."""
    liveness: bool = True
    """Add the swerve-backup and shield-trained rows."""
    settings: str = ",".join(f"{a}A{o}O" for a, o in SETTINGS)
    """Comma-separated settings to run, of the paper's four (e.g. 4A4O)."""


def parse_methods(methods: str | Sequence[str]) -> tuple[str, ...]:
    """Methods from 'none,naive' or a sequence; each one of `mamps.filters.METHODS`."""
    names = methods.split(",") if isinstance(methods, str) else list(methods)
    names = [m.strip() for m in names if m.strip()]
    bad = [m for m in names if m not in METHODS]
    if bad or not names:
        given = methods if isinstance(methods, str) else ",".join(methods)
        what = f"unknown method {', '.join(bad)}" if bad else "no method"
        raise ValueError(f"--methods {given!r}: {what}; choose from {', '.join(METHODS)}.")
    return tuple(names)


def parse_settings(settings: str) -> tuple[tuple[int, int], ...]:
    """Settings (agents, obstacles) from '3A3O,4A4O', each one of the paper's four."""
    known = {f"{a}A{o}O": (a, o) for a, o in SETTINGS}
    names = [name.strip().upper() for name in settings.split(",") if name.strip()]
    bad = [name for name in names if name not in known]
    if bad or not names:
        what = f"unknown setting {', '.join(bad)}" if bad else "no setting"
        raise ValueError(f"--settings {settings!r}: {what}; choose from {', '.join(known)}.")
    return tuple(dict.fromkeys(known[name] for name in names))


def _check_episodes(episodes: int) -> None:
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"--episodes {episodes!r} is invalid: it must be an integer >= 1.")


def evaluate_setting(
    world: CarWorld,
    policy_name: str,
    methods: Sequence[str],
    episodes: int,
    seed: int,
    horizon: int | None = None,
    latency: bool = True,
    shield_world: CarWorld | None = None,
    disturbance_mode: str = "random",
    alpha: float = DEFAULT_ALPHA,
) -> tuple[list[dict[str, Any]], list[dict[str, Any]], dict[str, Episode]]:
    """Evaluate one setting and policy under several methods on the same paired episodes.

    The shields simulate `shield_world` (default: `world`, which is the world stepped; a
    disturbed world's slips are drawn by `disturbance_mode`, see `mamps.disturbances`).
    `alpha` is the CBF-QP filters' class-K gain (`mamps.filters.CBFFilter`).
    Returns the summary rows (the JSON schema), the per-episode rows and the episodes.
    """
    _check_episodes(episodes)
    simulated = world if shield_world is None else shield_world
    try:  # every refusal before anything is compiled
        shields = {m: make_filter(simulated, m, horizon, alpha=alpha) for m in methods}
    except ValueError as err:
        flags = {"method": "--methods", "horizon": "--horizon", "alpha": "--alpha"}
        raise ValueError(flag_message(str(err), flags)) from None
    try:
        disturb = make_disturbance(world, disturbance_mode)
    except ValueError as err:
        flags = {"disturbance_mode": "--disturbance-mode"}
        raise ValueError(flag_message(str(err), flags)) from None
    policy = cached_policy(policy_name, world)
    keys = episode_keys(seed, episodes)
    summary: list[dict[str, Any]] = []
    per_episode: list[dict[str, Any]] = []
    runs: dict[str, Episode] = {}
    for method, shield in shields.items():
        stats, rows, run = evaluate_episodes(world, policy, shield, keys=keys, disturb=disturb)
        lat = _latency(world, policy, shield, run) if latency else (float("nan"),) * 2
        head = {
            "agents": world.n_agents,
            "obstacles": world.n_obstacles,
            "arena_half_width": world.arena_half_width,
            "episode_steps": world.episode_steps,
            "safety": world.safety,
            "margin": world.margin,
            "policy": policy_name,
            "method": method,
            "backup": simulated.backup_name,
            "trained_shield": _trained_shield(policy_name, world),
            "seed": seed,
            **disturbance_fields(world, simulated, disturbance_mode),
        }
        infeasible = 1 - stats["certified_fraction"] if method in QP_METHODS else math.nan
        summary.append(
            {
                **head,
                **stats,
                "latency_us_median": lat[0],
                "latency_us_p99": lat[1],
                "infeasible_fraction": infeasible,
                "alpha": alpha if method in QP_METHODS else None,
            }
        )
        per_episode.extend({**head, **row} for row in rows)
        runs[method] = run
    return summary, per_episode, runs


def disturbance_fields(world: CarWorld, shield_world: CarWorld, mode: str) -> dict[str, Any]:
    """The disturbance columns of a row: D, the slips' mode and D2.

    D is the world's bound, the mode how its slips were drawn ("none" when D is 0), and D2
    the bound the shields assumed.
    """
    return {
        "disturbance": world.disturbance,
        "disturbance_mode": mode if world.disturbance > 0 else "none",
        "shield_disturbance": shield_world.disturbance,
    }


def _trained_shield(policy_name: str, world: CarWorld) -> str | None:
    """The shield a trained policy was trained under ("none", "mamps", ...); None if scripted."""
    from mamps.maddpg.policy import shipped_policy_path
    from mamps.named import policy_file
    from mamps.ppo import PPOConfig
    from mamps.ppo.policy import is_ppo_file, shipped_local_path

    path = policy_file(policy_name)
    if path is None and policy_name in ("maddpg", "maddpg-shielded"):
        shielded = policy_name == "maddpg-shielded"
        path = shipped_policy_path(world.n_agents, world.n_obstacles, shielded)
    if path is None and policy_name == "local":
        path = shipped_local_path()
    if path is None:
        return None
    if is_ppo_file(path):
        return str(PPOConfig(**policy_header(path).train).shield)
    return str(policy_header(path).train_config().shield)  # (a file may predate the field)


def policy_header(path: Path) -> Any:
    """The header of a MADDPG or PPO checkpoint (`mamps.checkpoint.Header`)."""
    from mamps.checkpoint import read_header
    from mamps.ppo.policy import is_ppo_file, read

    return read(path)[0] if is_ppo_file(path) else read_header(path)[0]


def _latency(world: CarWorld, policy: Any, shield: Any, run: Episode) -> tuple[float, float]:
    """Time batch-1 decisions on states visited by the run (spread over episodes and steps)."""
    agents = np.concatenate([run.start.agents[:, None], run.steps.agents], axis=1)
    e_count, t_count = agents.shape[:2]
    rng = np.random.default_rng(0)
    e = rng.integers(0, e_count, LATENCY_SAMPLES)
    t = rng.integers(0, t_count - 1, LATENCY_SAMPLES)
    steer = world.initial_steer((LATENCY_SAMPLES,))
    if steer is not None and run.steps.steer is not None:  # each state's memory (0 at t = 0)
        memory = np.asarray(run.steps.steer, np.float32)[e, np.maximum(t - 1, 0)]
        steer = jnp.asarray(np.where((t > 0)[:, None], memory, np.float32(0)))
    states = CarState(
        agents=jnp.asarray(agents[e, t]),
        goals=jnp.asarray(run.start.goals[e]),
        obstacles=jnp.asarray(run.start.obstacles[e]),
        t=jnp.asarray(t, jnp.int32),
        invalid_action=jnp.zeros((LATENCY_SAMPLES, world.n_agents), bool),
        steer=steer,
    )
    keys = jax.random.split(jax.random.key(1), LATENCY_SAMPLES)
    proposed = jax.jit(jax.vmap(policy))(states, keys)
    return decision_latency(shield, states, proposed)


def write_trajectories(
    path: Path,
    world: CarWorld,
    run: Episode,
    method: str,
    policy: str,
    shield_world: CarWorld | None = None,
    disturbance_mode: str = "random",
) -> Path:
    """Write one method's episodes as an .npz (positions, speeds, headings, actions, ...).

    The file also names the method, the policy, the shield's backup, the episode length and
    the disturbance columns of `disturbance_fields` (`shield_world` defaults to `world`).
    """
    shield_world = world if shield_world is None else shield_world
    extra = disturbance_fields(world, shield_world, disturbance_mode)
    agents = np.concatenate([run.start.agents[:, None], run.steps.agents], axis=1)
    arrays: dict[str, np.ndarray] = {
        "positions": agents[..., :2],
        "speeds": agents[..., 2],
        "headings": agents[..., 3],
        "goals": np.asarray(run.start.goals),
        "obstacles": np.asarray(run.start.obstacles),
        "actions": np.asarray(run.steps.actions),
        "use_learned": np.asarray(run.steps.use_learned),
        "method": np.asarray(method),
        "policy": np.asarray(policy),
        "backup": np.asarray(shield_world.backup_name),
        "robot_radius": np.asarray(world.robot_radius),
        "obstacle_radius": np.asarray(world.obstacle_radius),
        "dt": np.asarray(world.dt),
        "episode_steps": np.asarray(world.episode_steps),
    }
    arrays.update({name: np.asarray(value) for name, value in extra.items()})
    # numpy's stubs read a **dict of arrays as the bool allow_pickle argument
    np.savez_compressed(path, **arrays)  # type: ignore[arg-type]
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
    Rows of QP filters (`mamps.filters.QP_METHODS`) add the column of infeasible decisions.
    """
    qp = any(math.isfinite(r.get("infeasible_fraction", math.nan)) for r in rows)
    lines = [
        "| setting | policy | method | Pr(safe) [95% CI] | Pr(safe), sampled | Pr(goal) [95% CI]"
        " | Pr(stuck) [95% CI] | steps to goal | mean return | backup frac. | checks/step"
        " | certified | latency median / p99 (us) |" + (" infeasible QP |" if qp else ""),
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|" + ("---|" if qp else ""),
    ]
    for r in rows:
        extra = ""
        if qp:
            value = r.get("infeasible_fraction", math.nan)
            extra = f" {value:.3f} |" if math.isfinite(value) else " - |"
        lines.append(
            f"| {r['agents']}A{r['obstacles']}O | {r['policy']} | {_method_cell(r)} "
            f"| {_with_ci(r, 'pr_safe')} | {r['pr_safe_sampled']:.3f} | {_with_ci(r, 'pr_goal')} "
            f"| {_with_ci(r, 'pr_stuck')} | {r['mean_steps_to_goal']:.1f} "
            f"| {r['mean_return']:.1f} | {r['backup_fraction']:.3f} | {r['mean_iterations']:.2f} "
            f"| {r['certified_fraction']:.3f} "
            f"| {r['latency_us_median']:.0f} / {r['latency_us_p99']:.0f} |" + extra
        )
    return "\n".join(lines) + "\n"


def _method_cell(row: dict[str, Any]) -> str:
    """The method, with the backup it shields with ("mamps (swerve)").

    "none" and the other filters have none.
    """
    if row["method"] in ("none", *FILTERS) or "backup" not in row:
        return str(row["method"])
    return f"{row['method']} ({row['backup']})"


def _with_ci(row: dict[str, Any], name: str) -> str:
    lo, hi = row[name + "_ci"]
    return f"{row[name]:.3f} [{lo:.3f}, {hi:.3f}]"


def evaluate_command(cmd: EvaluateCommand) -> list[dict[str, Any]]:
    """Run `mamps evaluate`: check everything, evaluate, print the table, write the files."""
    names = parse_methods(cmd.methods)
    _check_episodes(cmd.episodes)
    traj_paths = _trajectory_paths(cmd.save_trajectories, names)
    output_files([cmd.json, cmd.csv, *traj_paths.values()], cmd.force)
    world, shield_world = _disturbed_worlds(cmd, _evaluation_world(cmd))
    summary, per_episode, runs = evaluate_setting(
        world,
        cmd.policy,
        names,
        cmd.episodes,
        cmd.seed,
        cmd.horizon,
        shield_world=shield_world,
        disturbance_mode=cmd.disturbance_mode,
    )
    print(markdown_table(summary), end="")
    if cmd.json is not None:
        write_json(cmd.json, summary)
    if cmd.csv is not None:
        write_csv(cmd.csv, per_episode)
    for method, path in traj_paths.items():
        write_trajectories(
            path, world, runs[method], method, cmd.policy, shield_world, cmd.disturbance_mode
        )
    return summary


def _disturbed_worlds(cmd: EvaluateCommand, world: CarWorld) -> tuple[CarWorld, CarWorld]:
    """The world stepped (--disturbance) and the one the shields simulate (--shield-...).

    Refusals are worded in flag terms.
    """
    shield_d = cmd.disturbance if cmd.shield_disturbance is None else cmd.shield_disturbance
    for flag, value in (("--disturbance", cmd.disturbance), ("--shield-disturbance", shield_d)):
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
            raise ValueError(f"{flag} {value!r} is invalid: it must be a finite number >= 0.")
    stepped = build_world(world, disturbance=float(cmd.disturbance))
    try:
        simulated = dataclasses.replace(world, disturbance=float(shield_d))
    except ValueError as err:
        flags = {**WORLD_FLAGS, "disturbance": "--shield-disturbance"}
        raise ValueError(flag_message(str(err), flags)) from None
    return stepped, simulated


def _evaluation_world(cmd: EvaluateCommand) -> CarWorld:
    """The world of `mamps evaluate`: the default one for a named policy, a checkpoint's own.

    `maddpg-shielded` runs in the world its shipped checkpoint was trained in (its backup).
    The flags a policy reads (the setting, the arena) must agree with its checkpoint; the
    others (backup, safety check, margin, episode length) apply to any policy.
    """
    from mamps.checkpoint import read_header
    from mamps.maddpg.policy import shipped_policy_path, shipped_world
    from mamps.named import policy_file
    from mamps.ppo.policy import is_ppo_file

    try:
        path = policy_file(cmd.policy)
    except ValueError as err:
        raise ValueError(flag_message(str(err), {"policy": "--policy"})) from None
    flags = cmd.world.world_fields()
    if path is None:
        n = 3 if cmd.agents is None else cmd.agents
        m = 3 if cmd.obstacles is None else cmd.obstacles
        shielded = cmd.policy == "maddpg-shielded"
        shipped = shipped_policy_path(n, m, shielded)
        if cmd.policy not in ("maddpg", "maddpg-shielded") or not shipped.is_file():
            # (for a missing shipped policy, its loader says which settings are shipped)
            return build_world(n_agents=n, n_obstacles=m, **flags)
        trained = read_header(shipped)[0].world_config()
        _check_agreement(shipped, trained, arena_half_width=cmd.world.arena_half_width)
        if shielded:
            return build_world(shipped_world(n, m, shielded=True), **flags)
        return build_world(n_agents=n, n_obstacles=m, **flags)
    world = policy_header(path).world_config()
    size = {
        "n_agents": cmd.agents,
        "n_obstacles": cmd.obstacles,
        "arena_half_width": cmd.world.arena_half_width,
    }
    if is_ppo_file(path):  # a local policy runs in a world of any size
        given = {k: v for k, v in size.items() if v is not None}
        if any(given.get(k, getattr(world, k)) != getattr(world, k) for k in SETTING_SIZE):
            # another setting: its arena and episode length are the default world's (as for
            # the named policy "local"), not the training world's, unless flagged
            default = CarWorld()
            given = {**{k: getattr(default, k) for k in SETTING_EXTENT}, **given}
        return build_world(world, **{**given, **flags})
    _check_agreement(path, world, **size)
    return build_world(world, **flags)


def _check_agreement(path: Path, trained: CarWorld, **given: Any) -> None:
    """Refuse world flags (None: not given) that contradict the world a policy was trained in."""
    for name, value in given.items():
        have = getattr(trained, name)
        if value is not None and value != have:
            raise ValueError(
                f"{WORLD_FLAGS[name]} {value} contradicts {path}, trained with {have}."
            )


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


def reproduce_command(cmd: ReproduceCommand) -> Path:
    """Run `mamps reproduce` (see `ReproduceCommand`) into `cmd.out`; returns the folder."""
    from tqdm import tqdm

    from mamps import figures

    names = parse_methods(cmd.methods)
    settings = parse_settings(cmd.settings)
    _check_episodes(cmd.episodes)
    episodes, seed, out = cmd.episodes, cmd.seed, Path(cmd.out)
    output_folder(out, cmd.force)
    arms: list[tuple[str, BackupName, tuple[str, ...]]] = [("maddpg", "brake", names)]
    arms += LIVENESS_ARMS if cmd.liveness else ()
    summary: list[dict[str, Any]] = []
    per_episode: list[dict[str, Any]] = []
    last_runs: dict[str, tuple[CarWorld, Episode]] = {}
    t0 = time.perf_counter()
    bar = tqdm(settings, desc="settings", unit="setting")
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
    if not cmd.liveness:
        command += " --no-liveness"
    if settings != SETTINGS:
        command += f" --settings {','.join(f'{a}A{o}O' for a, o in settings)}"
    (out / "results.md").write_text(
        f"# Results ({episodes} paired episodes per setting, seed {seed})\n\n"
        f"Produced by `{command}` in {time.perf_counter() - t0:.0f} s.\n\n" + table
    )
    figures.fig4(summary, out / "fig4_safety_goal.png")
    figures.fig3(out / "fig3_training_curves.png")
    figures.fig2(out / "fig2_naive_vs_mamps.png")
    for label, (world, run) in last_runs.items():  # the last setting's episodes
        setting = f"{world.n_agents}A{world.n_obstacles}O"
        figures.episode_gif_from_run(
            world,
            run,
            0,
            out / f"episode_{setting.lower()}_{figures.file_label(label)}.gif",
            title=f"{setting}, {label}",
        )
    print(f"results in {out}/")
    return out
