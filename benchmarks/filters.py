"""Decision time of every safety filter at N = 4 and N = 256, in one process.

Each method decides the goal policy's proposals on mid-episode states of unshielded goal
episodes (steps 30-70, the states `mamps.evaluate.decision_latency` times: jitted, batch 1)
at the 4A4O density (N cars, N obstacles, arena half-width sqrt(N)/2; MAMPS with the planned
backup at N = 256 and the swerve at N = 4). Ratios are against MAMPS at the same N.
`orca (fresh)` is ORCA building a fresh RVO2 simulator at every decision (`OrcaFilter(world,
keep=False)`), the reference for `orca`, which keeps one simulator per obstacle layout (the
warm-up's decisions build them) and gives the same velocities.

    .venv/bin/python benchmarks/filters.py [--sizes 4,256] [--samples 100]
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

import mamps
from mamps.baselines import goal_policy
from mamps.cars import CarState, CarWorld
from mamps.compare import large_world
from mamps.episode import episode_keys, run_episodes
from mamps.evaluate import decision_latency
from mamps.filters import OrcaFilter, make_filter


def mid_episode_states(world: CarWorld, count: int) -> tuple[CarState, jax.Array]:
    """`count` states of unshielded goal episodes (steps 30-70) and the goal's proposals."""
    policy = goal_policy(world)
    run = run_episodes(world, policy, None, episode_keys(0, 2), steps=71)
    rng = np.random.default_rng(0)
    e, t = rng.integers(0, 2, count), rng.integers(30, 71, count)
    states = CarState(
        agents=jnp.asarray(run.steps.agents[e, t]),
        goals=jnp.asarray(run.start.goals[e]),
        obstacles=jnp.asarray(run.start.obstacles[e]),
        t=jnp.asarray(t, jnp.int32),
        invalid_action=jnp.zeros((count, world.n_agents), bool),
        steer=world.initial_steer((count,)),
    )
    proposed = jax.jit(jax.vmap(policy))(states, jax.random.split(jax.random.key(1), count))
    return states, proposed


def main() -> None:
    """Print one line per (N, method): median and p99 decision time and the ratio to MAMPS."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="4,256")
    parser.add_argument("--samples", type=int, default=100)
    args = parser.parse_args()
    mamps.configure_cpu()
    print("| N | method | median us | p99 us | median / MAMPS |\n|---|---|---|---|---|")
    for n in (int(v) for v in args.sizes.split(",")):
        world = CarWorld(n_agents=4, n_obstacles=4) if n == 4 else large_world(n)
        states, proposed = mid_episode_states(world, args.samples)
        methods = ["mamps", "cbf", "cbf-dec", "orca"] if n <= 16 else ["mamps", "cbf-dec", "orca"]
        filters = {m: make_filter(world, m) for m in methods}
        filters["orca (fresh)"] = OrcaFilter(world, keep=False)
        base = None
        for method, filt in filters.items():
            median, p99 = decision_latency(filt, states, proposed)
            base = median if base is None else base
            ratio = median / base
            print(f"| {n} | {method} | {median:.0f} | {p99:.0f} | {ratio:.2f} |", flush=True)


if __name__ == "__main__":
    main()
