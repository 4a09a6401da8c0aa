"""Prototype, not part of the library: would cars that may reverse get stuck less under MAMPS?

Run from the repository root:
`.venv/bin/python docs/liveness/reverse_prototype.py [--episodes 200] [--policy FILE ...]`
evaluates each policy (default: the shipped shield-trained 4A4O one) under MAMPS in its own
world and in `Reverse`, the same world with reversing allowed; `--train OUT` first trains
4A4O under MAMPS in `Reverse` (the shipped shield-trained recipe: `TrainConfig(shield="mamps",
total_steps=120000, seed=2)`) and evaluates its best policy too.

`Reverse`: speeds lie in [-REVERSE_SPEED, max_speed]; a step whose acceleration would carry
the speed through zero stops at zero (braking never reverses within a step); a car at rest
reverses on a negative acceleration. Its backup brakes towards rest (the swerve's steering
while moving forward, straight while reversing) and holds a car at rest with zero
acceleration, so it is still a function of the state alone that stops every car within the
horizon and keeps a car at rest at rest (what Theorem 1 needs). The early decision
(`recovers_within`) assumes v >= 0 and is left out. Nothing else of the library knows about
it (the broad phase, the robust shield, the NumPy transcription, the checkpoints' world).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np
from common import arguments, outcome_cells
from jax import Array

from mamps import CarState, CarWorld, Shield
from mamps.cars import F32, dynamics
from mamps.episode import episode_keys, run_episodes
from mamps.maddpg.config import TrainConfig
from mamps.maddpg.policy import load_policy_file, shipped_policy_path, shipped_world
from mamps.maddpg.run import train

REVERSE_SPEED = 0.5
"""Fastest reversing speed (m/s)."""


class Reverse(CarWorld):
    """The car world with reversing allowed (see the module's docstring)."""

    recovers_within = None  # type: ignore[assignment]  (its stopping bound assumes v >= 0)

    def backup(self, state: CarState) -> Array:
        """Brake towards rest: the swerve forward, straight in reverse, zero at rest."""
        forward = CarWorld.backup(self, state)
        v = state.speeds
        accel = jnp.where(v > 0, forward[:, 0], jnp.where(v < 0, F32(self.max_accel), F32(0)))
        return jnp.stack([accel, jnp.where(v > 0, forward[:, 1], F32(0))], axis=-1)


def reverse_euler(world: CarWorld, agents: Array, accel: Array, steer: Array, sincos: Any) -> Array:
    """The Euler step's formula, with `Reverse`'s speeds in a `Reverse` world."""
    if not isinstance(world, Reverse):
        return FORWARD_EULER(world, agents, accel, steer, sincos)
    x, y, v, theta = (agents[..., i] for i in range(4))
    dt = F32(world.dt)
    sin, cos = sincos(theta)
    speed = jnp.clip(v + accel * dt, F32(-REVERSE_SPEED), F32(world.max_speed))
    speed = jnp.where(((v > 0) & (speed < 0)) | ((v < 0) & (speed > 0)), F32(0), speed)
    heading = theta + (v / F32(world.wheelbase)) * dynamics.tan_steer(world, steer) * dt
    return jnp.stack([x + v * cos * dt, y + v * sin * dt, speed, heading], axis=-1)


FORWARD_EULER = dynamics.euler
dynamics.euler = reverse_euler  # the library's one step formula, replaced for this prototype


def evaluate(path: Path, episodes: int) -> None:
    """Pr(goal), Pr(stuck), Pr(safe) under MAMPS in the shipped 4A4O world and in `Reverse`."""
    actors = load_policy_file(path)
    plain = shipped_world(4, 4, shielded=True)
    reverse = Reverse(**{f.name: getattr(plain, f.name) for f in dataclasses.fields(plain)})
    for name, world in (("no reversing", plain), ("Reverse", reverse)):

        def policy(state: CarState, key: Array, world: CarWorld = world) -> Array:  # noqa: ARG001
            return actors(world.observe(state))

        run = run_episodes(world, policy, Shield(world, "mamps"), episode_keys(7, episodes))
        reversing = np.mean(run.steps.agents[..., 2] < 0)
        print(f"| {path} | {name} | {outcome_cells(run)} | {reversing:.3f} |", flush=True)


def main() -> None:
    """Train (with `--train`) and evaluate."""
    parser = arguments(__doc__, seed=False)
    parser.add_argument("--policy", type=Path, nargs="*", default=None)
    parser.add_argument("--train", type=Path, default=None, help="train 4A4O into this folder")
    args = parser.parse_args()
    paths = list(args.policy or [shipped_policy_path(4, 4, shielded=True)])
    if args.train is not None:
        plain = shipped_world(4, 4, shielded=True)
        world = Reverse(**{f.name: getattr(plain, f.name) for f in dataclasses.fields(plain)})
        train(world, TrainConfig(shield="mamps", total_steps=120000, seed=2), args.train)
        paths.append(args.train / "best_policy.eqx")
    print(
        "| policy | world | Pr(goal) | Pr(stuck) | Pr(safe) | certified | backup frac. "
        "| reversing steps |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for path in paths:
        evaluate(path, args.episodes)


if __name__ == "__main__":
    main()
