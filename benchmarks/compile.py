"""XLA compile time of representative mamps programs, under XLA flag variants, with their bits.

Run: `.venv/bin/python benchmarks/compile.py [--variants default slp] [--repeats 2]`.

Most of the test suite's time and each command's start-up is XLA compilation (tests/conftest.py
logs it per test). This prints, for each program below, its compile time in a fresh
interpreter (no persistent cache) under each variant of `XLA_FLAGS`, the ratio against the
default in the same run, and whether the program's outputs are bit for bit the default's
(a SHA-256 of every output array): a flag that changes the bits changes what a seed gives,
so it is no test-only or default candidate. Variants run alternately, `--repeats` times each;
the table keeps each variant's best time per program.

Programs (`PROGRAMS`): a batch-1 MAMPS decision at N = 4, M = 4 (swerve and brake backups);
8 goal-policy 4A4O MAMPS episodes of 300 steps, vmapped; `CarWorld.reset`; the broad-phase
brake shield at N = 64; a tiny trainer iteration (tests/test_maddpg.py's TINY). Compile time is
`jax.jit(f).lower(*args).compile()`'s wall time, the trainer's its first call less its second.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time
from typing import Any

VARIANTS: dict[str, dict[str, str]] = {
    "default": {},
    "fast-compile": {"XLA_FLAGS": "--xla_cpu_opt_preset=CPU_OPT_PRESET_FAST_COMPILE"},
    "opt-0": {"XLA_FLAGS": "--xla_backend_optimization_level=0"},
    "cheap-llvm": {"XLA_FLAGS": "--xla_llvm_disable_expensive_passes=true"},
    "split-1": {"XLA_FLAGS": "--xla_cpu_parallel_codegen_split_count=1"},
    "xla-loops": {"MAMPS_SMALL_LOOP_BYTES": "0"},
}
"""Each variant's environment: `XLA_FLAGS` added to the environment's (`mamps.configure_cpu()`
adds its small-loop threshold to these), other variables set; "xla-loops" keeps XLA's own
small-while-loop threshold."""


def _digest(tree: Any) -> str:
    import equinox as eqx
    import jax
    import numpy as np

    h = hashlib.sha256()
    for leaf in jax.tree.leaves(eqx.filter(tree, eqx.is_array)):
        if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            leaf = jax.random.key_data(leaf)
        h.update(np.asarray(leaf).tobytes())
    return h.hexdigest()[:12]


def _timed_compile(fn: Any, *args: Any) -> tuple[float, str]:
    import jax

    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    seconds = time.perf_counter() - t0
    return seconds, _digest(compiled(*args))


def _programs() -> dict[str, Any]:
    import jax
    import jax.numpy as jnp

    import mamps
    from mamps.baselines import goal_policy
    from mamps.episode import episode_fn, episode_keys
    from scale import scale_world  # benchmarks/scale.py (this folder is on sys.path)

    def decision(backup: str) -> Any:
        def make() -> tuple[float, str]:
            world = mamps.CarWorld(n_agents=4, n_obstacles=4, backup_policy=backup)  # type: ignore[arg-type]
            state = world.reset(jax.random.key(0))
            proposed = jnp.tile(jnp.array([1.0, 0.3]), (4, 1))
            return _timed_compile(mamps.Shield(world, method="mamps"), state, proposed)

        return make

    def episodes() -> tuple[float, str]:
        world = mamps.CarWorld(n_agents=4, n_obstacles=4)
        run = jax.vmap(episode_fn(world, goal_policy(world), mamps.Shield(world), 300))
        return _timed_compile(run, episode_keys(0, 8))

    def reset() -> tuple[float, str]:
        world = mamps.CarWorld(n_agents=4, n_obstacles=4)
        return _timed_compile(world.reset, jax.random.key(3))

    def broad_phase() -> tuple[float, str]:
        world = scale_world(64, "brake", "on")  # benchmarks/scale.py's world at N = 64
        state = world.reset(jax.random.key(0))
        proposed = jnp.tile(jnp.array([1.0, 0.3]), (64, 1))
        return _timed_compile(mamps.Shield(world, method="mamps"), state, proposed)

    def trainer() -> tuple[float, str]:
        sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))
        from mamps.maddpg.config import TrainConfig
        from mamps.maddpg.train import init_state, make_iteration
        from test_maddpg import TINY

        world, cfg = mamps.CarWorld(n_agents=2, n_obstacles=1), TrainConfig(**TINY)
        state, iteration = init_state(world, cfg), make_iteration(world, cfg)
        jax.block_until_ready(state)
        t0 = time.perf_counter()
        out = jax.block_until_ready(iteration(state))
        t1 = time.perf_counter()
        jax.block_until_ready(iteration(state))
        t2 = time.perf_counter()
        return (t1 - t0) - (t2 - t1), _digest(out)

    return {
        "decision N=4 swerve": decision("swerve"),
        "decision N=4 brake": decision("brake"),
        "8 episodes 4A4O mamps": episodes,
        "reset 4A4O": reset,
        "broad phase N=64 brake": broad_phase,
        "trainer iteration (tiny)": trainer,
    }


def child() -> None:
    import mamps

    mamps.configure_cpu()
    results = {name: make() for name, make in _programs().items()}
    print(json.dumps(results))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child()
        return
    variants = ["default"] + [v for v in args.variants if v != "default"]
    best: dict[str, dict[str, float]] = {v: {} for v in variants}
    bits: dict[str, dict[str, str]] = {v: {} for v in variants}
    for _ in range(args.repeats):
        for variant in variants:
            env = dict(os.environ)
            for name, value in VARIANTS[variant].items():
                kept = env.get(name, "") if name == "XLA_FLAGS" else ""
                env[name] = f"{kept} {value}".strip()
            out = subprocess.run(
                [sys.executable, __file__, "--child"], env=env, capture_output=True, text=True
            )
            if out.returncode:
                print(f"{variant}: failed\n{out.stderr[-2000:]}", file=sys.stderr)
                best[variant] = {}
                continue
            for name, (seconds, digest) in json.loads(out.stdout.splitlines()[-1]).items():
                best[variant][name] = min(seconds, best[variant].get(name, float("inf")))
                bits[variant][name] = digest
    names = list(best["default"])
    head = "| program | " + " | ".join(variants) + " |"
    print(head)
    print("|" + "---|" * (len(variants) + 1))
    for name in names:
        cells = [f"{best['default'][name]:.2f} s"]
        for v in variants[1:]:
            if name not in best[v]:
                cells.append("failed")
                continue
            same = "same bits" if bits[v][name] == bits["default"][name] else "bits differ"
            cells.append(f"{best[v][name] / best['default'][name]:.2f}x, {same}")
        print(f"| {name} | " + " | ".join(cells) + " |")
    total = {v: sum(best[v].values()) for v in variants if best[v]}
    print("total: " + ", ".join(f"{v} {s:.1f} s" for v, s in total.items()))


if __name__ == "__main__":
    main()
