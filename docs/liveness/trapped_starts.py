"""How many cars start where no safe path leads away, and what becomes of them.

Run from the repository root: `.venv/bin/python docs/liveness/trapped_starts.py [--episodes
200] [--seed 7]` (docs/backups.md, "What stays stuck"). For each setting it takes the start
states of `episode_keys(seed, episodes)` (`CarWorld.reset`, the paper's placement) and marks
the cars that have no way out from an obstacle alone: neither the straight path ahead (15 cm)
nor either full-lock quarter turn keeps the clearance from the obstacles (`way_out` with the
other cars moved far away, so a car that only another car blocks is not counted: that car
may move). A car that cannot reverse and is hemmed in like this cannot pass the obstacle
without touching it. Then it runs the shipped shield-trained policy on those episodes under
MAMPS and unshielded and prints, per setting, what became of the marked cars and how much of
the shielded cars' misses they are; the last columns compare Pr(goal) over the unmarked cars.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from common import SETTINGS, arguments, print_table
from jax import Array

from mamps import CarState, CarWorld, Shield
from mamps.cars import F32
from mamps.episode import episode_keys, outcomes, run_episodes
from mamps.geometry import segment_within
from mamps.maddpg.policy import load_policy, shipped_world

FAR = 1e3
"""Where the other cars are moved to when only the obstacles are asked about (m)."""
ESCAPE_LENGTH = 0.15
"""Length of the straight way out (m)."""
ESCAPE_TURN = math.pi / 2
"""Heading change along a full-lock way out (rad)."""
SLACK = 1e-4
"""Distance a way out keeps beyond the clearance (m)."""


def way_out(world: CarWorld, state: CarState) -> Array:
    """bool[N]: car i has a way out where it stands.

    Its straight path (ESCAPE_LENGTH) or one of its two full-lock quarter turns is farther
    than the clearance (plus SLACK) from every obstacle and every other car.
    """
    n = world.n_agents
    p, th = state.positions, state.headings
    objects = jnp.concatenate([p, state.obstacles])  # (N + M, 2)
    clear = jnp.asarray(
        [world.agent_clearance] * n + [world.obstacle_clearance] * world.n_obstacles, F32
    )
    clear_sq = (clear + F32(SLACK)) ** 2
    other = ~jnp.eye(n, n + world.n_obstacles, dtype=bool)  # (N, N + M)
    heading = jnp.stack([jnp.cos(th), jnp.sin(th)], axis=-1)  # (N, 2)
    r0 = p[:, None] - objects[None]  # (N, N + M, 2): car minus object
    r1 = r0 + F32(ESCAPE_LENGTH) * heading[:, None]
    straight = ~segment_within(r0[..., 0], r0[..., 1], r1[..., 0], r1[..., 1], clear_sq)
    ways = [straight]
    radius = F32(world.wheelbase / math.tan(world.max_steer))
    for side in (1.0, -1.0):
        normal = side * jnp.stack([-jnp.sin(th), jnp.cos(th)], axis=-1)  # towards the centre
        centre = p + radius * normal  # (N, 2)
        u0 = p - centre  # (N, 2), length radius
        w = objects[None] - centre[:, None]  # (N, N + M, 2)
        cross = u0[:, None, 0] * w[..., 1] - u0[:, None, 1] * w[..., 0]
        dot = u0[:, None, 0] * w[..., 0] + u0[:, None, 1] * w[..., 1]
        angle = jnp.arctan2(side * cross, dot)  # from the car, the way it turns
        on_arc = (angle >= 0) & (angle <= ESCAPE_TURN)
        to_circle = jnp.abs(jnp.hypot(w[..., 0], w[..., 1]) - radius)
        c, s = math.cos(ESCAPE_TURN), side * math.sin(ESCAPE_TURN)
        end = centre + jnp.stack(
            [c * u0[:, 0] - s * u0[:, 1], s * u0[:, 0] + c * u0[:, 1]], axis=-1
        )
        to_start = jnp.hypot(r0[..., 0], r0[..., 1])
        d_end = end[:, None] - objects[None]
        to_end = jnp.hypot(d_end[..., 0], d_end[..., 1])
        distance = jnp.where(on_arc, to_circle, jnp.minimum(to_start, to_end))
        ways.append(distance**2 > clear_sq[None])
    clear_of_all = [jnp.all(way | ~other, axis=1) for way in ways]
    return clear_of_all[0] | clear_of_all[1] | clear_of_all[2]


def hemmed_in(world: CarWorld, state: CarState) -> Array:
    """bool[N]: car i has no way out from the obstacles alone (the others moved away)."""
    n = world.n_agents
    away = FAR + 10.0 * jnp.arange(n, dtype=jnp.float32)[:, None]  # far apart, too

    def alone(i: int) -> Array:
        agents = state.agents.at[:, :2].set(away).at[i].set(state.agents[i])
        return ~way_out(world, dataclasses.replace(state, agents=agents))[i]

    return jnp.stack([alone(i) for i in range(n)])


def row(n_agents: int, n_obstacles: int, episodes: int, seed: int) -> str:
    """The markdown row of one setting."""
    world = shipped_world(n_agents, n_obstacles, shielded=True)
    actors = load_policy(n_agents, n_obstacles, shielded=True)

    def policy(state: CarState, key: Array) -> Array:  # noqa: ARG001 (deterministic)
        return actors(world.observe(state))

    keys = episode_keys(seed, episodes)
    outcome = {}
    for name, shield in (("mamps", Shield(world, "mamps")), ("none", None)):
        run = run_episodes(world, policy, shield, keys)
        out = outcomes(run)
        outcome[name] = (np.asarray(out.reached), np.asarray(out.stuck), np.asarray(out.safe))
    marked = np.asarray(jax.vmap(lambda s: hemmed_in(world, s))(run.start))
    reached, stuck, safe = outcome["mamps"]
    bare_reached, _, bare_safe = outcome["none"]  # unshielded
    others = ~marked
    return (
        f"| {n_agents}A{n_obstacles}O | {marked.sum()} of {marked.size} ({marked.mean():.3f}) "
        f"| {reached[marked].mean():.2f} / {stuck[marked].mean():.2f} "
        f"| {bare_reached[marked].mean():.2f} / {bare_safe[marked].mean():.2f} "
        f"| {(stuck & marked).sum()} of {stuck.sum()} | {(~reached & marked).sum()} of "
        f"{(~reached).sum()} | {reached.mean():.3f} / {bare_reached.mean():.3f} "
        f"| {reached[others].mean():.3f} / {bare_reached[others].mean():.3f} "
        f"| {safe.mean():.3f} / {bare_safe.mean():.3f} |"
    )


def main() -> None:
    """Every setting's row, under one header."""
    parser = arguments(__doc__)
    args = parser.parse_args()
    columns = [
        "setting",
        "hemmed in at the start",
        "of them under MAMPS: reached / stuck",
        "of them unshielded: reached / safe",
        "of MAMPS's stuck",
        "of MAMPS's unreached",
        "Pr(goal) MAMPS / unshielded, all cars",
        "the same, the other cars",
        "Pr(safe) MAMPS / unshielded, all cars",
    ]
    print_table(columns, (row(a, o, args.episodes, args.seed) for a, o in SETTINGS))


if __name__ == "__main__":
    main()
