"""Shield your own robots: planar double-integrator drones under MAMPS.

The shield only sees the `mamps.MultiAgentSystem` protocol, so shielding other dynamics means
writing a handful of pure JAX functions. Here: N point robots in the plane, state
[x, y, vx, vy], action a 2-D acceleration (|a_i| <= max_accel per axis, |v_i| <= max_speed per
axis), explicit Euler. Safe: every pair of robots at least `clearance` apart, checked in
continuous time over each Euler step (positions move on straight segments, so the closest
approach has a closed form). Stable: at rest and safe. Backup: brake each axis as hard as
allowed; the step's `mamps.brake_to_rest` lands the speed on exactly 0, for any dt.

Run: `.venv/bin/python examples/custom_system.py` (about 10 s). It shields a reckless policy
(everyone accelerates towards the centroid, plus noise) on a batch of episodes and prints how
many robot-episodes collide with and without the shield, and how often the shield overrides.
"""

from __future__ import annotations

import argparse
import dataclasses
import math

import jax
import jax.numpy as jnp
from jax import Array

import mamps


@dataclasses.dataclass(frozen=True)
class Drones:
    """N planar double integrators; the state is a bare (N, 4) array [x, y, vx, vy]."""

    n_agents: int = 6
    dt: float = 0.03
    max_accel: float = 2.0
    max_speed: float = 1.0
    clearance: float = 0.3
    arena: float = 2.0

    action_dim = 2

    @property
    def recovery_horizon(self) -> int:
        """States a backup rollout must hold: braking from max_speed, plus the start state."""
        return mamps.rest_steps(self.max_speed, self.max_accel, self.dt) + 1

    def step(self, state: Array, actions: Array) -> Array:
        """Explicit Euler; braking that reaches or passes zero speed ends exactly at rest.

        Non-finite actions need no handling here: the shield never passes one on.
        """
        a = jnp.clip(actions, -self.max_accel, self.max_accel)
        p, v = state[:, :2], state[:, 2:]
        v_next = mamps.brake_to_rest(v, a, self.dt)
        return jnp.concatenate(
            [p + v * self.dt, jnp.clip(v_next, -self.max_speed, self.max_speed)], -1
        )

    def _pairs_ok(self, p0: Array, p1: Array) -> Array:
        """bool[N]: robot i keeps `clearance` from every other robot on the segments p0->p1."""
        r0 = p0[:, None] - p0[None]  # (N, N, 2) relative start
        d = (p1[:, None] - p1[None]) - r0  # relative displacement over the step
        s = jnp.clip(-jnp.sum(r0 * d, -1) / jnp.maximum(jnp.sum(d * d, -1), 1e-12), 0.0, 1.0)
        closest = jnp.sum((r0 + s[..., None] * d) ** 2, -1)
        closest = jnp.minimum(closest, jnp.sum((p1[:, None] - p1[None]) ** 2, -1))
        others = ~jnp.eye(self.n_agents, dtype=bool)
        return jnp.all((closest >= self.clearance**2) | ~others, axis=1)

    def safe(self, state: Array) -> Array:
        """bool[N]: robot i is `clearance` from every other robot."""
        return self._pairs_ok(state[:, :2], state[:, :2])

    def safe_step(self, state: Array, next_state: Array) -> Array:
        """bool[N]: robot i keeps `clearance` during the whole step (continuous time)."""
        return self._pairs_ok(state[:, :2], next_state[:, :2])

    def stable(self, state: Array) -> Array:
        """bool[N]: robot i is at rest and safe."""
        return jnp.all(state[:, 2:] == 0, axis=1) & self.safe(state)

    def backup(self, state: Array) -> Array:
        """Full braking on each moving axis (the step ends it exactly at 0); 0 at rest."""
        return -self.max_accel * jnp.sign(state[:, 2:])

    def agent_leaves(self, state: Array) -> Array:
        """The per-agent arrays of a state (for `check_system`): the whole (N, 4) array."""
        return state

    def reset(self, key: Array) -> Array:
        """Robots at rest on a jittered grid, `clearance` apart or more (a stable start)."""
        side = math.ceil(math.sqrt(self.n_agents))
        spacing = 2 * self.arena / side
        if spacing < 2 * self.clearance:
            raise ValueError(f"arena={self.arena} is too small for {self.n_agents} robots.")
        cells = jnp.stack(jnp.meshgrid(jnp.arange(side), jnp.arange(side)), -1).reshape(-1, 2)
        centres = (cells[: self.n_agents] + 0.5) * spacing - self.arena
        slack = spacing / 2 - self.clearance / 2
        jitter = jax.random.uniform(key, (self.n_agents, 2), minval=-slack, maxval=slack)
        return jnp.concatenate([centres + jitter, jnp.zeros((self.n_agents, 2))], -1)


def reckless(system: Drones, state: Array, key: Array) -> Array:
    """Everyone accelerates towards the centroid of the others, plus noise: it collides."""
    p = state[:, :2]
    towards = (jnp.sum(p, 0) - p) / (system.n_agents - 1) - p
    noise = jax.random.normal(key, p.shape)
    return system.max_accel * (towards / (jnp.linalg.norm(towards, axis=1, keepdims=True) + 1e-6)
                               + 0.5 * noise)  # fmt: skip


def episodes(system: Drones, shielded: bool, count: int, steps: int, seed: int) -> dict[str, Array]:
    """Run `count` episodes of the reckless policy, with or without the MAMPS shield.

    Per robot-episode: `unsafe` (unsafe at some step) and `backup` (fraction of its steps on
    the backup); per episode: `certified` (every shielded action was certified).
    """
    shield = mamps.Shield(system, "mamps")

    def one(key: Array) -> dict[str, Array]:
        def body(state: Array, k: Array) -> tuple[Array, dict[str, Array]]:
            proposed = reckless(system, state, k)
            if shielded:
                actions, info = shield(state, proposed)
                learned, certified = info.use_learned, info.certified
            else:
                actions, learned, certified = proposed, jnp.ones(system.n_agents, bool), True
            nxt = system.step(state, actions)
            out = {"unsafe": ~system.safe_step(state, nxt), "learned": learned}
            return nxt, out | {"certified": jnp.asarray(certified)}

        k_start, k_run = jax.random.split(key)
        _, out = jax.lax.scan(body, system.reset(k_start), jax.random.split(k_run, steps))
        return {
            "unsafe": jnp.any(out["unsafe"], axis=0),
            "backup": 1 - jnp.mean(out["learned"], axis=0),
            "certified": jnp.all(out["certified"]),
        }

    keys = jax.random.split(jax.random.key(seed), count)
    return jax.jit(jax.vmap(one))(keys)


def main(argv: list[str] | None = None) -> dict[str, dict[str, float]]:
    """Print and return the unshielded and shielded outcomes."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=64)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--agents", type=int, default=6)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    system = Drones(n_agents=args.agents)
    assert isinstance(system, mamps.MultiAgentSystem)  # the protocol is all the shield needs
    # Before trusting the shield with new dynamics, test the assumptions of its guarantee
    # (stable within safe, a backup that stops within recovery_horizon, ...) on sample
    # states: at rest, moving at random speeds, and at the speed limits (braking from there
    # takes longest, and must end exactly at rest).
    keys = jax.random.split(jax.random.key(args.seed), 256)
    starts = jax.vmap(system.reset)(keys)
    speeds = jax.random.uniform(keys[0], (256, system.n_agents, 2), minval=-1.0, maxval=1.0)
    moving = starts.at[..., 2:].set(system.max_speed * speeds)
    limits = starts.at[..., 2:].set(system.max_speed * jnp.where(speeds < 0, -1.0, 1.0))
    checked = mamps.check_system(system, jnp.concatenate([starts, moving, limits]))
    print(f"check_system: {checked['agent_states']} agent-states pass")
    results = {}
    for shielded in (False, True):
        r = episodes(system, shielded, args.episodes, args.steps, args.seed)
        name = "MAMPS-shielded" if shielded else "unshielded"
        results[name] = {k: float(jnp.mean(v)) for k, v in r.items()}
        line = f"{name:>15}: {int(r['unsafe'].sum())} of {r['unsafe'].size} robot-episodes unsafe"
        if shielded:
            line += (f", {results[name]['backup']:.0%} of robot-steps on the backup, every "
                     f"action certified: {bool(r['certified'].all())}")  # fmt: skip
        print(line)
    return results


if __name__ == "__main__":
    main()
