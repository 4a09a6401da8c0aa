"""Prototype, not part of the library: a shield that prefers resting states with a way out.

Run from the repository root: `.venv/bin/python docs/liveness/escape_prototype.py
[--episodes 200] [--settings 4A4O,...] [--policy FILE ...] [--train OUT]`.

The residual deadlocks (docs/shield.md, "What is left stuck") are cars stopped within a
millimetre of the clearance with the nearest object less than 90 degrees off the heading: a
car that cannot reverse never leaves such a stop. Here a car at rest counts as stable only
where it also has a way out: the straight path ahead (ESCAPE_LENGTH) or one of the two
full-lock arcs (a quarter turn on the turning circle) clear of every obstacle and of every
other car where it stands (`Escape.stable`). The shield `Prefer` first runs MAMPS on that
system; where it certifies, its actions are taken, else those of plain MAMPS. Safety rests on
plain MAMPS alone: a stable state of `Escape` is a stable state of the car world, so what the
first certifies the second would too, and the induction of Theorem 1 goes through on the
plain stable set; the preference only changes which certified actions are taken (it makes
the backup take over earlier, where the plain shield would stop a car in a trap).

Evaluates the shipped shield-trained policies under MAMPS and under `Prefer`;
`--train OUT` trains 4A4O under `Prefer` (the shipped recipe: `TrainConfig(shield="mamps",
total_steps=120000, seed=2)`, the collection's shield replaced) and evaluates it too.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
from common import arguments, outcome_cells
from jax import Array

from mamps import CarState, CarWorld, Shield
from mamps.cars import F32
from mamps.episode import episode_keys, run_episodes
from mamps.geometry import segment_within
from mamps.maddpg.policy import load_policy_file, shipped_policy_path, shipped_world

ESCAPE_LENGTH = 0.15
"""Length of the straight way out (m)."""
ESCAPE_TURN = math.pi / 2
"""Heading change along a full-lock way out (rad)."""
SLACK = 1e-4
"""Distance a way out keeps beyond the clearance (m)."""


class Escape(CarWorld):
    """The car world whose stable set asks a car at rest for a way out as well."""

    recovers_within = None  # type: ignore[assignment]  (it does not know where a car stops)

    def stable(self, state: CarState) -> Array:
        """bool[N]: at rest, safe, and with a way out (`escape`)."""
        return CarWorld.stable(self, state) & self.escape(state)

    def step_checks(self, state: CarState, next_state: CarState) -> tuple[Array, Array]:
        """The car world's, with this stable set."""
        ok, _ = CarWorld.step_checks(self, state, next_state)
        return ok, ok & self.stable(next_state)

    def escape(self, state: CarState) -> Array:
        """bool[N]: car i has a way out where it stands.

        Its straight path (ESCAPE_LENGTH) or one of its two full-lock quarter turns is
        farther than the clearance (plus SLACK) from every obstacle and every other car.
        """
        n = self.n_agents
        p, th = state.positions, state.headings
        objects = jnp.concatenate([p, state.obstacles])  # (N + M, 2)
        clear = jnp.asarray(
            [self.agent_clearance] * n + [self.obstacle_clearance] * self.n_obstacles, F32
        )
        clear_sq = (clear + F32(SLACK)) ** 2
        other = ~jnp.eye(n, n + self.n_obstacles, dtype=bool)  # (N, N + M)
        heading = jnp.stack([jnp.cos(th), jnp.sin(th)], axis=-1)  # (N, 2)
        r0 = p[:, None] - objects[None]  # (N, N + M, 2): car minus object
        r1 = r0 + F32(ESCAPE_LENGTH) * heading[:, None]
        straight = ~segment_within(r0[..., 0], r0[..., 1], r1[..., 0], r1[..., 1], clear_sq)
        ways = [straight]
        radius = F32(self.wheelbase / math.tan(self.max_steer))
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


class Prefer:
    """MAMPS on `Escape` where it certifies, else MAMPS on the car world."""

    def __init__(self, world: CarWorld) -> None:
        fields = {f.name: getattr(world, f.name) for f in dataclasses.fields(world)}
        self.strict = Shield(Escape(**fields), "mamps")
        self.plain = Shield(world, "mamps")
        self.system = world

    def __call__(self, state: CarState, proposed: Array) -> tuple[Array, Any]:
        """The preferred shield's actions and info."""
        strict_actions, strict_info = self.strict(state, proposed)

        def plain(_: Any) -> tuple[Array, Any]:
            return self.plain(state, proposed)

        return jax.lax.cond(
            strict_info.certified, lambda _: (strict_actions, strict_info), plain, None
        )


def evaluate(path: Path, world: CarWorld, episodes: int) -> None:
    """Pr(goal), Pr(stuck), Pr(safe), certified under MAMPS and under `Prefer`."""
    actors = load_policy_file(path)

    def policy(state: CarState, key: Array) -> Array:  # noqa: ARG001 (deterministic)
        return actors(world.observe(state))

    for name, shield in (("MAMPS", Shield(world, "mamps")), ("Prefer", Prefer(world))):
        run = run_episodes(world, policy, shield, episode_keys(7, episodes))
        print(f"| {path} | {name} | {outcome_cells(run)} |", flush=True)


def main() -> None:
    """Train (with `--train`) and evaluate."""
    parser = arguments(__doc__, seed=False)
    parser.add_argument("--settings", default="4A4O")
    parser.add_argument("--train", type=Path, default=None, help="train 4A4O into this folder")
    parser.add_argument("--policy", type=Path, nargs="*", default=[], help="4A4O files, too")
    args = parser.parse_args()
    print("| policy | shield | Pr(goal) | Pr(stuck) | Pr(safe) | certified | backup frac. |")
    print("|---|---|---|---|---|---|---|")
    for setting in args.settings.upper().split(","):
        n_agents, n_obstacles = int(setting[0]), int(setting[2])
        world = shipped_world(n_agents, n_obstacles, shielded=True)
        evaluate(shipped_policy_path(n_agents, n_obstacles, shielded=True), world, args.episodes)
    for path in args.policy:
        evaluate(path, shipped_world(4, 4, shielded=True), args.episodes)
    if args.train is not None:
        from mamps.maddpg import run as runner
        from mamps.maddpg import train as trainer
        from mamps.maddpg.config import TrainConfig
        from mamps.maddpg.run import train

        world = shipped_world(4, 4, shielded=True)
        for module in (trainer, runner):  # the collection's and the held-out evaluations' shield
            module.training_shield = lambda world, cfg: Prefer(world)  # type: ignore[attr-defined]
        train(world, TrainConfig(shield="mamps", total_steps=120000, seed=2), args.train)
        evaluate(args.train / "best_policy.eqx", world, args.episodes)


if __name__ == "__main__":
    main()
