"""Time of one MAMPS decision in the unicycle swarm, against one bare step (docs/own_robots.md).

Run from the repository root: `.venv/bin/python docs/own_robots/decision_time.py`. For 16
robots (4 x 4, 8 rectangles) and 64 robots (8 x 8, 32 rectangles) it takes the states of a
MAMPS-shielded go-to-goal episode of `examples/unicycle_swarm.py` (steps 32 to 95, where
robots are moving among each other), and times, at batch 1 and jitted, the shield's decision
for the controller's proposal and, as the plain reference in the same run, the world's step.
It prints the median microseconds of each and their ratio.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import jax
import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "examples"))
import unicycle_swarm as us  # noqa: E402

import mamps  # noqa: E402

SETTINGS = ((16, 8, 4.0), (64, 32, 8.0))


def median_us(fn, states, proposals) -> float:  # type: ignore[no-untyped-def]
    """Median wall time (us) of `fn(state, proposal)` over the samples, after a warm-up."""
    jax.block_until_ready(fn(states[0], proposals[0]))
    times = []
    for s, p in zip(states, proposals, strict=True):
        begin = time.perf_counter()
        jax.block_until_ready(fn(s, p))
        times.append(time.perf_counter() - begin)
    return 1e6 * float(np.median(times))


def visited_states(world: us.UnicycleSwarm, shield: mamps.Shield, steps: int) -> us.SwarmState:
    """The states (steps, ...) of one MAMPS-shielded go-to-goal episode from reset key 0."""

    def run(state: us.SwarmState, key: jax.Array) -> tuple[us.SwarmState, us.SwarmState]:
        del key
        return world.step(state, shield.actions(state, world.go_to_goal(state))), state

    start = world.reset(jax.random.key(0))
    program = jax.jit(lambda s: jax.lax.scan(run, s, jax.random.split(jax.random.key(1), steps)))
    return program(start)[1]


def main() -> None:
    """Print one line per setting."""
    mamps.configure_cpu()
    for n, m, area in SETTINGS:
        world = us.UnicycleSwarm(n_agents=n, n_obstacles=m, area=area)
        shield = mamps.Shield(world, "mamps")
        visited = visited_states(world, shield, 96)
        states = [jax.tree.map(lambda a, t=t: a[t], visited) for t in range(32, 96)]
        proposals = [world.go_to_goal(s) for s in states]
        t_shield = median_us(jax.jit(shield.actions), states, proposals)
        t_step = median_us(jax.jit(world.step), states, proposals)
        print(
            f"agents={n} obstacles={m} area={area:g} horizon={world.recovery_horizon} "
            f"decision_us={t_shield:.0f} step_us={t_step:.0f} ratio={t_shield / t_step:.1f}"
        )


if __name__ == "__main__":
    main()
