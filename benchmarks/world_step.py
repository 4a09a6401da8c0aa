"""Env-steps/s of `CarWorld.step` in a jit-compiled scan, next to a vectorised NumPy step.

Run: `.venv/bin/python benchmarks/world_step.py [--steps-b1 N] [--steps-b1024 N]`.

Both sides advance the same start states with the same pre-drawn actions (float32), and the
script checks that they agree over the first steps before it prints a markdown table. Each time is
the best of `--repeats` runs after a warm-up (JAX's includes no compilation).
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

import mamps
from mamps import CarState, CarWorld

CHECK_STEPS = 200
"""Steps over which JAX and NumPy must agree to 1e-4 before anything is timed."""


def numpy_step(world: CarWorld, agents: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """The same Euler step in plain vectorised NumPy over leading batch axes (float32)."""
    f32 = np.float32
    invalid = ~np.all(np.isfinite(actions), axis=-1, keepdims=True)
    actions = np.where(invalid, np.array([-world.max_accel, 0.0], f32), actions)
    accel = np.clip(actions[..., 0], f32(-world.max_accel), f32(world.max_accel))
    steer = np.clip(actions[..., 1], f32(-world.max_steer), f32(world.max_steer))
    x, y, v, theta = agents[..., 0], agents[..., 1], agents[..., 2], agents[..., 3]
    dt = f32(world.dt)
    out = np.empty_like(agents)
    out[..., 0] = x + v * np.cos(theta) * dt
    out[..., 1] = y + v * np.sin(theta) * dt
    out[..., 2] = np.clip(v + accel * dt, f32(0), f32(world.max_speed))
    out[..., 3] = theta + (v / f32(world.wheelbase)) * np.tan(steer) * dt
    return out


def numpy_rollout(world: CarWorld, agents: np.ndarray, actions: np.ndarray) -> np.ndarray:
    for a in actions:
        agents = numpy_step(world, agents, a)
    return agents


def jax_rollout(world: CarWorld, batched: bool) -> Callable[[CarState, jax.Array], CarState]:
    step = jax.vmap(world.step) if batched else world.step

    def run(state: CarState, actions: jax.Array) -> CarState:
        return jax.lax.scan(lambda s, a: (step(s, a), None), state, actions)[0]

    return jax.jit(run)


def best_time(fn: Callable[[], object], repeats: int) -> float:
    fn()  # warm-up (compilation, caches)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    return min(times)


def measure(world: CarWorld, batch: int, steps: int, repeats: int) -> dict[str, float]:
    key = jax.random.key(batch)
    k_reset, k_act = jax.random.split(key)
    batched = batch > 1
    if batched:
        state = jax.vmap(world.reset)(jax.random.split(k_reset, batch))
        shape: tuple[int, ...] = (steps, batch, world.n_agents, 2)
    else:
        state = world.reset(k_reset)
        shape = (steps, world.n_agents, 2)
    high = jnp.array([world.max_accel, world.max_steer])
    actions = jax.random.uniform(k_act, shape, minval=-1.5, maxval=1.5) * high
    actions_np = np.asarray(actions, np.float32)
    agents_np = np.asarray(state.agents, np.float32)

    rollout = jax_rollout(world, batched)
    # Same physics first: compare the first CHECK_STEPS steps (float32 rounding differences
    # grow along long rollouts, so the full length is no fair test of agreement).
    check = min(steps, CHECK_STEPS)
    got = np.asarray(rollout(state, actions[:check]).agents)
    diff = float(np.max(np.abs(got - numpy_rollout(world, agents_np, actions_np[:check]))))
    if not diff < 1e-4:
        raise AssertionError(f"JAX and NumPy rollouts disagree by {diff} at batch {batch}.")
    t_jax = best_time(lambda: rollout(state, actions), repeats)
    t_np = best_time(lambda: numpy_rollout(world, agents_np, actions_np), repeats)
    total = batch * steps
    return {"jax": total / t_jax, "numpy": total / t_np, "diff": diff}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps-b1", type=int, default=20_000, help="rollout length, batch 1")
    parser.add_argument("--steps-b1024", type=int, default=500, help="rollout length, batch 1024")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs (best is kept)")
    args = parser.parse_args()
    mamps.configure_cpu()

    world = CarWorld()  # the paper's setting: 3 agents, 3 obstacles
    rows = [
        (1, measure(world, 1, args.steps_b1, args.repeats)),
        (1024, measure(world, 1024, args.steps_b1024, args.repeats)),
    ]
    print(
        f"CarWorld.step, {world.n_agents} agents, {world.n_obstacles} obstacles; "
        f"jax {jax.__version__} on {jax.devices()[0].platform}, numpy {np.__version__}, "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs\n"
    )
    print("| batch | JAX scan (env-steps/s) | NumPy (env-steps/s) | ratio |")
    print("|---:|---:|---:|---:|")
    for batch, r in rows:
        ratio = r["jax"] / r["numpy"]
        print(f"| {batch} | {r['jax']:,.0f} | {r['numpy']:,.0f} | {ratio:.1f}x |")
    worst = max(r["diff"] for _, r in rows)
    print(f"\nJAX and NumPy agree to {worst:.1e} over the first {CHECK_STEPS} steps.")


if __name__ == "__main__":
    main()
