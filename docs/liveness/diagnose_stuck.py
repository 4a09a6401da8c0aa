"""Where the shipped shield-trained policies still get stuck under MAMPS, and how.

Run from the repository root: `.venv/bin/python docs/liveness/diagnose_stuck.py [--episodes
200] [--seed 7] [--settings 4A4O,...] [--swerve SLOW,FRACTION]`. For each setting it runs
the shipped shield-trained policy under MAMPS in its own world (the default swerve backup)
on `episode_keys(seed, episodes)`, takes the stuck agents (never at the goal, at rest for
the last `STUCK_STEPS` steps, the `pr_stuck` of `mamps evaluate`) and describes their last
state: the nearest other car or obstacle, by its gap (centre distance minus the clearance)
and its bearing from the car's heading; whether that car is stuck too (two cars holding each
other); the goal's bearing; and the approach (the last step at which the car moved, its top
speed over the 40 steps before it). `--swerve` runs the same policies with other swerve
braking parameters. Prints one markdown row per setting, with its Pr(goal) (docs/backups.md,
"What stays stuck").
"""

from __future__ import annotations

import dataclasses

import numpy as np
from common import SETTINGS, arguments, print_table

from mamps import Shield
from mamps.episode import episode_keys, outcomes, run_episodes
from mamps.maddpg.policy import load_policy, shipped_world

APPROACH_STEPS = 40
"""Steps before the final stop over which the approach speed is taken."""


def wrapped(angle: np.ndarray) -> np.ndarray:
    """Angles in degrees, wrapped to [-180, 180)."""
    return np.degrees((angle + np.pi) % (2 * np.pi) - np.pi)


def diagnose(
    n_agents: int, n_obstacles: int, episodes: int, seed: int, swerve: tuple[float, float] | None
) -> str:
    """The markdown row of one setting (`swerve`: the backup's slow speed and fraction)."""
    world = shipped_world(n_agents, n_obstacles, shielded=True)
    if swerve is not None:
        world = dataclasses.replace(
            world, swerve_slow_speed=swerve[0], swerve_decel_fraction=swerve[1]
        )
    actors = load_policy(n_agents, n_obstacles, shielded=True)

    def policy(state, key):  # noqa: ANN001, ANN202, ARG001 (deterministic actors)
        return actors(world.observe(state))

    run = run_episodes(world, policy, Shield(world, "mamps"), episode_keys(seed, episodes))
    agents = run.steps.agents  # (E, T, N, 4)
    speed = agents[..., 2]
    out = outcomes(run)
    reached, stuck = np.asarray(out.reached), np.asarray(out.stuck)
    totals = f"{reached.mean():.3f} | {np.mean(np.asarray(out.safe)):.3f}"
    clearance = np.asarray(
        [world.agent_clearance] * n_agents + [world.obstacle_clearance] * n_obstacles
    )
    gaps, bearings, car_nearest, mutual, goal_bearings, last_moves, peaks = ([] for _ in range(7))
    for e, i in zip(*np.nonzero(stuck), strict=True):
        final = agents[e, -1]
        position, heading = final[i, :2], final[i, 3]
        others = np.concatenate([final[:, :2], run.start.obstacles[e]])
        offset = others - position
        gap = np.hypot(offset[:, 0], offset[:, 1]) - clearance
        gap[i] = np.inf
        j = int(np.argmin(gap))
        gaps.append(gap[j])
        bearings.append(wrapped(np.arctan2(offset[j, 1], offset[j, 0]) - heading))
        car_nearest.append(j < n_agents)
        mutual.append(j < n_agents and stuck[e, j])
        to_goal = run.start.goals[e, i] - position
        goal_bearings.append(wrapped(np.arctan2(to_goal[1], to_goal[0]) - heading))
        moving = np.nonzero(speed[e, :, i] > 0)[0]
        last = int(moving.max()) if moving.size else -1
        last_moves.append(last)
        peaks.append(
            speed[e, max(0, last - APPROACH_STEPS) : last + 1, i].max() if last >= 0 else 0
        )
    count = int(stuck.sum())
    if not count:
        return (
            f"| {n_agents}A{n_obstacles}O | 0 of {stuck.size} | | | | | | | {reached.mean():.3f} |"
        )
    gaps_mm = np.asarray(gaps) * 1e3
    bearing = np.abs(np.asarray(bearings))
    p10, p50, p90 = np.percentile(last_moves, [10, 50, 90])
    return (
        f"| {n_agents}A{n_obstacles}O | {count} of {stuck.size} ({count / stuck.size:.3f}) "
        f"| {np.median(gaps_mm):.1f} ({np.mean(gaps_mm < 10):.2f}) "
        f"| {np.mean(bearing < 30):.2f} / {np.mean((bearing >= 30) & (bearing < 90)):.2f} "
        f"/ {np.mean(bearing >= 90):.2f} "
        f"| {np.mean(car_nearest):.2f} ({np.mean(mutual):.2f}) "
        f"| {np.median(np.abs(goal_bearings)):.0f} "
        f"| {p10:.0f} / {p50:.0f} / {p90:.0f} | {np.median(peaks):.3f} | {totals} |"
    )


def main() -> None:
    """Every setting's row, under one header."""
    parser = arguments(__doc__)
    parser.add_argument("--settings", default="3A3O,3A4O,4A3O,4A4O", help="e.g. 4A4O,3A4O")
    parser.add_argument(
        "--swerve",
        default=None,
        help="SLOW,FRACTION: the swerve's swerve_slow_speed and swerve_decel_fraction "
        "(default: each policy's world's)",
    )
    args = parser.parse_args()
    swerve = None if args.swerve is None else tuple(map(float, args.swerve.split(",")))
    if swerve is not None and len(swerve) != 2:
        parser.error("--swerve takes SLOW,FRACTION")
    wanted = args.settings.upper().split(",")
    unknown = set(wanted) - {f"{a}A{o}O" for a, o in SETTINGS}
    if unknown:
        parser.error(f"--settings: unknown {', '.join(sorted(unknown))}")
    columns = [
        "setting",
        "stuck agents",
        "gap to the nearest, median mm (share < 10 mm)",
        "nearest at abs. bearing < 30 / 30-90 / >= 90 deg",
        "nearest is a car (stuck too)",
        "goal abs. bearing, median deg",
        "last moving step p10 / p50 / p90",
        f"top speed over the {APPROACH_STEPS} steps before, median",
        "Pr(goal)",
        "Pr(safe)",
    ]
    chosen = [(a, o) for a, o in SETTINGS if f"{a}A{o}O" in wanted]
    print_table(
        columns,
        (diagnose(a, o, args.episodes, args.seed, swerve) for a, o in chosen),  # type: ignore[arg-type]
    )


if __name__ == "__main__":
    main()
