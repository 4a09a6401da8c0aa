"""`mamps demo`: the main job of `make demo`."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from mamps.cars import CarWorld


def demo(out: Path = Path("demo-out"), agents: int = 3, obstacles: int = 3, steps: int = 120,
         seed: int = 0) -> Path:
    """Render a short random-policy episode of the car world to a GIF and print where it is.

    Args:
        out: Folder to write into (created if missing).
        agents: Number of agents.
        obstacles: Number of obstacles.
        steps: Episode length in steps.
        seed: Random seed for the start state and the actions.
    """
    from mamps.render import episode_gif

    world = CarWorld(n_agents=agents, n_obstacles=obstacles)
    key_reset, key_act = jax.random.split(jax.random.key(seed))
    state = world.reset(key_reset)
    actions = jax.random.uniform(key_act, (steps, agents, 2), minval=-1.0, maxval=1.0)
    actions = actions * np.array([world.max_accel, world.max_steer], np.float32)

    def body(s, a):
        s = world.step(s, a)
        return s, s

    _, states = jax.lax.scan(body, state, actions)
    states = jax.tree.map(lambda a0, rest: np.concatenate([np.asarray(a0)[None], rest]),
                          state, jax.device_get(states))
    out.mkdir(parents=True, exist_ok=True)
    path = episode_gif(world, states, out / "random_episode.gif")
    print(f"wrote {path}")
    return path
