"""What each of the car world's speed-ups buys: the library with and without it, in one run.

Run: `.venv/bin/python benchmarks/speedups.py [--rounds 5]`.

Variants of the 4A4O swerve world (and of the N = 1024 brake world for the broad phase):

- `library`: as it is;
- `-reduction`: the swerve's nearest object by min-reductions instead of one variadic
  reduction (`mamps.cars.backups.swerve_steer` below 17 neighbours);
- `-polynomials`: XLA's sin, cos and tan instead of Cephes' float32 polynomials
  (`mamps.cars.trig`), everywhere;
- `-early`: no early decision (`CarWorld.recovers_within`) in the shield's rollouts.

Workloads, each a benchmark a user runs: a batch-1 MAMPS decision at N = 4 (median over
mid-episode states, as benchmarks/shield.py draws them), 1,024 MAMPS decisions in one vmapped
call, 64 shielded episodes of the goal policy in one vmapped program (the evaluation's and
the trainer's batch workload, env-steps/s) and a batch-1 decision at N = 1,024 with the brake
and its broad phase. The variants' decisions are checked equal to the library's first. Each
figure is the median over `--rounds` interleaved rounds; the ratio is how many times slower
the variant is (above 1: the speed-up pays).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import mamps
from mamps import CarWorld, Shield
from mamps.baselines import goal_policy
from mamps.cars import trig
from mamps.episode import episode_fn, episode_keys

sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(Path(__file__).parent.parent / "tests"))
from scale import mid_episode_states as scale_states  # noqa: E402
from scale import scale_world  # noqa: E402
from shield import mid_episode_states  # noqa: E402
from test_fast_paths import PlainSwerve  # noqa: E402

VARIANTS = ("library", "-reduction", "-polynomials", "-early")


class MinReductionWorld(CarWorld):
    @property
    def backup_object(self) -> Any:
        return PlainSwerve()  # tests/test_fast_paths.py: the same steering by min-reductions


class NoEarlyWorld(CarWorld):
    recovers_within = None


def _like(cls: type[CarWorld], world: CarWorld) -> CarWorld:
    return cls(**{f.name: getattr(world, f.name) for f in dataclasses.fields(world)})


@contextlib.contextmanager
def _variant(name: str) -> Iterator[None]:
    """XLA's sin, cos and tan in place of the polynomials while `-polynomials` compiles."""
    saved = trig.sincos_poly, trig.tan_quarter_pi
    if name == "-polynomials":
        trig.sincos_poly, trig.tan_quarter_pi = trig.sincos_xla, jnp.tan
    try:
        yield
    finally:
        trig.sincos_poly, trig.tan_quarter_pi = saved


def _world(name: str, world: CarWorld) -> CarWorld:
    if name == "-reduction":
        return _like(MinReductionWorld, world)
    if name == "-early":
        return _like(NoEarlyWorld, world)
    return world


def _seconds(fn: Callable[..., Any], *args: Any) -> float:
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    mamps.configure_cpu()

    base = CarWorld(n_agents=4, n_obstacles=4)
    states, proposed = mid_episode_states(base, episodes=16, steps=300, every=10)
    samples = [jax.tree.map(lambda a, i=i: a[i], (states, proposed)) for i in range(len(proposed))]
    pick = np.random.default_rng(0).integers(0, len(proposed), 1024)
    batch = jax.tree.map(lambda a: a[pick], (states, proposed))
    keys = episode_keys(0, 64)
    crowd = scale_world(1024, "brake", "auto")
    crowd_states, crowd_proposed = scale_states(crowd, episodes=1)
    crowd_one = jax.tree.map(lambda a: a[0], (crowd_states, crowd_proposed))

    programs: dict[str, dict[str, Any]] = {}
    for name in VARIANTS:
        with _variant(name):
            world = _world(name, base)
            shield = Shield(world, "mamps")
            programs[name] = {
                "one": jax.jit(shield.actions).lower(*samples[0]).compile(),
                "batch": jax.jit(jax.vmap(shield.actions)).lower(*batch).compile(),
                "episodes": jax.jit(jax.vmap(episode_fn(world, goal_policy(world), shield, 300)))
                .lower(keys)
                .compile(),
            }
            if name in ("library", "-polynomials"):
                crowd_shield = Shield(crowd, "mamps")
                programs[name]["crowd"] = jax.jit(crowd_shield.actions).lower(*crowd_one).compile()
        same = np.array_equal(programs[name]["batch"](*batch), programs["library"]["batch"](*batch))
        print(f"{name}: 1,024 decisions equal to the library's: {same}", file=sys.stderr)

    times: dict[str, dict[str, list[float]]] = {
        n: {"one": [], "batch": [], "episodes": [], "crowd": []} for n in VARIANTS
    }
    for _ in range(args.rounds):
        for name in VARIANTS:
            p = programs[name]
            for s in samples[:50]:
                jax.block_until_ready(p["one"](*s))
            one = [_seconds(p["one"], *s) for s in samples]
            times[name]["one"].append(float(np.median(one)) * 1e6)
            times[name]["batch"].append(1024 / _seconds(p["batch"], *batch))
            times[name]["episodes"].append(64 * 300 / _seconds(p["episodes"], keys))
            if "crowd" in p:
                jax.block_until_ready(p["crowd"](*crowd_one))
                times[name]["crowd"].append(_seconds(p["crowd"], *crowd_one) * 1e3)

    med = {
        n: {k: float(np.median(v)) if v else float("nan") for k, v in t.items()}
        for n, t in times.items()
    }
    lib = med["library"]
    print(
        "| variant | batch-1 decision, N = 4 (us) | 1,024 decisions (per s) "
        "| shielded episodes (env-steps/s) | N = 1,024 brake decision (ms) |"
    )
    print("|---|---|---|---|---|")
    for name in VARIANTS:
        m = med[name]
        crowd_cell = (
            "-" if np.isnan(m["crowd"]) else f"{m['crowd']:.1f} ({m['crowd'] / lib['crowd']:.2f}x)"
        )
        print(
            f"| {name} | {m['one']:.1f} ({m['one'] / lib['one']:.2f}x) "
            f"| {m['batch']:,.0f} ({lib['batch'] / m['batch']:.2f}x) "
            f"| {m['episodes']:,.0f} ({lib['episodes'] / m['episodes']:.2f}x) | {crowd_cell} |"
        )


if __name__ == "__main__":
    main()
