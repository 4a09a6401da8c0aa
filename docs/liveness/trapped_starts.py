"""How many cars start where no safe path leads away, and what becomes of them.

Run from the repository root: `.venv/bin/python docs/liveness/trapped_starts.py [--episodes
200] [--seed 7]`. For each setting it takes the start states of `episode_keys(seed,
episodes)` (`CarWorld.reset`, the paper's placement) and marks the cars that have no way out
from an obstacle alone: neither the straight path ahead (15 cm) nor either full-lock quarter
turn keeps the clearance from the obstacles (`escape_prototype.Escape.escape` with the other
cars moved far away, so a car that only another car blocks is not counted: that car may
move). A car that cannot reverse and is hemmed in like this cannot pass the obstacle without
touching it. Then it runs the shipped shield-trained policy on those episodes under MAMPS and
unshielded and prints, per setting, what became of the marked cars and how much of the
shielded cars' misses they are; the last columns compare Pr(goal) over the unmarked cars.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from common import SETTINGS, arguments, print_table
from escape_prototype import Escape
from jax import Array

from mamps import CarState, Shield
from mamps.episode import episode_keys, outcomes, run_episodes
from mamps.maddpg.policy import load_policy, shipped_world

FAR = 1e3
"""Where the other cars are moved to when only the obstacles are asked about (m)."""


def hemmed_in(world: Escape, state: CarState) -> Array:
    """bool[N]: car i has no way out from the obstacles alone (the others moved away)."""
    n = world.n_agents
    away = FAR + 10.0 * jnp.arange(n, dtype=jnp.float32)[:, None]  # far apart, too

    def alone(i: int) -> Array:
        agents = state.agents.at[:, :2].set(away).at[i].set(state.agents[i])
        return ~world.escape(dataclasses.replace(state, agents=agents))[i]

    return jnp.stack([alone(i) for i in range(n)])


def row(n_agents: int, n_obstacles: int, episodes: int, seed: int) -> str:
    """The markdown row of one setting."""
    world = shipped_world(n_agents, n_obstacles, shielded=True)
    escape = Escape(**{f.name: getattr(world, f.name) for f in dataclasses.fields(world)})
    actors = load_policy(n_agents, n_obstacles, shielded=True)

    def policy(state: CarState, key: Array) -> Array:  # noqa: ARG001 (deterministic)
        return actors(world.observe(state))

    keys = episode_keys(seed, episodes)
    outcome = {}
    for name, shield in (("mamps", Shield(world, "mamps")), ("none", None)):
        run = run_episodes(world, policy, shield, keys)
        out = outcomes(run)
        outcome[name] = (np.asarray(out.reached), np.asarray(out.stuck), np.asarray(out.safe))
    marked = np.asarray(jax.vmap(lambda s: hemmed_in(escape, s))(run.start))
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
