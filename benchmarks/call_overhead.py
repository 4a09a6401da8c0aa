"""What one batch-1 jitted call costs before any shield work: outputs, their pytree type, a start.

A shield decision at batch 1 is mostly the cost of one XLA execution (docs/benchmarks.md).
This times, in one process (separate interpreters of one script differ by up to 2.5x on a
2-core machine) and in blocks of consecutive calls in a rotating order, trivial jitted
functions of the shield's arguments that return the shield's outputs in different forms, and
the shield itself at a stable start (no rollout runs) and on mid-episode states of the README
loop, and 40 reductions as XLA reduce ops against the same unrolled into elementwise ORs.
Ratios are against the plain tuple.

    .venv/bin/python benchmarks/call_overhead.py [--calls 4000] [--rounds 3]
"""

from __future__ import annotations

import argparse
import functools
import itertools
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import mamps

sys.path.insert(0, str(Path(__file__).parent))
from shield import readme_loop_states  # noqa: E402


class InfoTuple(NamedTuple):
    use_learned: jax.Array
    recoverable: jax.Array
    certified: jax.Array
    iterations: jax.Array


def trivial(kind: str) -> Callable[..., Any]:
    """A jitted function of (state, proposed) returning the shield's outputs as `kind`."""

    @jax.jit
    def f(state: mamps.CarState, proposed: jax.Array) -> Any:
        flags = state.invalid_action
        parts = (flags, ~flags, state.t >= 0, state.t)
        info = {
            "mamps.ShieldInfo": lambda: mamps.ShieldInfo(*parts),
            "NamedTuple": lambda: InfoTuple(*parts),
            "tuple": lambda: parts,
            "two arrays": lambda: parts[:2],
        }[kind]()
        return proposed + 1, info

    return f


def unrolled_any(x: jax.Array, axis: int) -> jax.Array:
    """`jnp.any(x, axis)` as elementwise ORs of the slices along `axis` (no reduce op)."""
    columns = [jax.lax.index_in_dim(x, j, axis, keepdims=False) for j in range(x.shape[axis])]
    return functools.reduce(jnp.logical_or, columns)


def reductions(fold: Callable[..., jax.Array], count: int = 40) -> Callable[..., Any]:
    """A jitted function of `count` any-reductions of (4, 8) rows, by `fold`."""

    @jax.jit
    def f(x: jax.Array) -> jax.Array:
        acc = jnp.zeros(x.shape[0], bool)
        for k in range(count):
            acc = acc ^ fold(x * (k + 1) > 1.5, axis=1)
        return acc

    return f


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=4000, help="calls per function and round")
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    mamps.configure_cpu()

    world = mamps.CarWorld(n_agents=4, n_obstacles=4)
    shield = jax.jit(mamps.Shield(world, method="mamps"))
    start = world.reset(jax.random.key(0))
    proposed = jnp.tile(jnp.array([1.0, 0.3]), (4, 1))
    states, props = readme_loop_states(world, episodes=1)
    count = jax.tree.leaves(states)[0].shape[0]
    mid = itertools.cycle(
        [(jax.tree.map(lambda x, i=i: x[i], states), props[i]) for i in range(count)]
    )

    kinds = ("tuple", "mamps.ShieldInfo", "NamedTuple", "two arrays")
    fns = {k: trivial(k) for k in kinds}
    calls = {k: (lambda f=f: f(start, proposed)) for k, f in fns.items()}
    calls["shield at a stable start"] = lambda: shield(start, proposed)

    def shield_mid() -> object:
        return shield(*next(mid))

    calls["shield, README loop states"] = shield_mid
    # XLA's CPU runtime allocates a placeholder for each value of a reduce op's reducer on
    # every execution (docs/benchmarks.md): 40 reduce ops against the same 40 unrolled
    rows = jnp.linspace(0, 1, 32).reshape(4, 8)
    for name, fold in (("40 jnp.any (4, 8)", jnp.any), ("40 unrolled any (4, 8)", unrolled_any)):
        jitted = reductions(fold)
        calls[name] = lambda f=jitted: f(rows)
    for call in calls.values():
        jax.block_until_ready(call())
    times: dict[str, list[float]] = {k: [] for k in calls}
    order = list(calls)
    for r in range(args.rounds):
        # Blocks of consecutive calls of one function, in a rotating order: interleaving call
        # by call makes each function pay for the caches its predecessor left cold.
        for name in order[r % len(order) :] + order[: r % len(order)]:
            call = calls[name]
            for _ in range(args.calls):
                t0 = time.perf_counter()
                call()
                times[name].append(time.perf_counter() - t0)
    base = float(np.median(times["tuple"]))
    print(f"jax {jax.__version__}; median of {args.rounds} blocks of {args.calls} calls each")
    print("| call | median us | vs tuple |\n|---|---:|---:|")
    for name, ts in times.items():
        med = float(np.median(ts))
        print(f"| {name} | {med * 1e6:.1f} | {med / base:.2f}x |")
    ratio = np.median(times["40 jnp.any (4, 8)"]) / np.median(times["40 unrolled any (4, 8)"])
    print(f"40 reduce ops cost {ratio:.2f}x the same reductions unrolled")


if __name__ == "__main__":
    main()
