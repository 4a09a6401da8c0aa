"""Shield decision latency and throughput, next to the literal NumPy transcription.

Run: `.venv/bin/python benchmarks/shield.py [--calls N] [--quick]`.

States are realistic mid-episode states: episodes from `world.reset` driven by a roaming
policy (`wander`) under the MAMPS shield, sampled every 10 steps from step 20 on, so the cars
move at varied speeds among each other (the script prints their speed profile and how often
MAMPS intervenes on them). The proposed actions are the policy's at those states.

Before anything is timed, the JAX decisions are compared with tests/reference_shield.py
(Algorithm 1 line by line in NumPy) on the N=4 states. Latencies are per decision: one
jit-compiled call on one state, `block_until_ready`, cycling through the states; median and
p99 over `--calls` calls after a warm-up.

Two paths are reported. The synchronous path: this process runs `mamps.configure_cpu()`
(every row but the README's). The README path: fresh child interpreters that run the
README's shielding loop verbatim, `mamps.configure_cpu()` included (which turns async
dispatch off unless `MAMPS_ASYNC_DISPATCH=1` and raises XLA's small-while-loop threshold
unless `MAMPS_SMALL_LOOP_BYTES=0`)
(the full-throttle policy, 300 steps per episode, eager `world.step`) and time each
`shield(state, proposed)` call and a trivial jitted call of the same arguments (the floor),
each two ways: waited (`block_until_ready` on the outputs, as every other row) and as
written (the call alone, counted only where its outputs were computed when it returned, as
they are under synchronous dispatch), then time the benchmark's own states. Children with
`MAMPS_SMALL_LOOP_BYTES=0` (XLA's threshold) and `MAMPS_ASYNC_DISPATCH=1` (JAX's dispatch)
alternate with the defaults `--readme-runs` times; each row is the median of the runs'
medians.

The shield's early decision (`CarWorld.recovers_within`; docs/shield.md) is compared with the
same world without it (`Plain`: the same decisions, checked here too) on the N=4 states, in
this process and in the README child.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import mamps
from mamps import CarState, CarWorld, Shield
from mamps.evaluate import decision_latency

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
import reference_shield as ref  # noqa: E402  (the tests' literal transcription)

WARMUP_STEPS = 20
"""Episode steps before the first sampled state."""


class Plain(CarWorld):
    """The car world without the shield's early decision (the reference for its speed-up)."""

    recovers_within = None


def plain(world: CarWorld) -> Plain:
    return Plain(**{f.name: getattr(world, f.name) for f in dataclasses.fields(world)})


def wander(world: CarWorld, state: CarState, key: jax.Array) -> jax.Array:
    """A roaming policy: acceleration uniform in [-0.5, 1] (speeding up on average), steering
    N(0, 0.3); it ignores everything around it, so the shield has to act at encounters."""
    k_accel, k_steer = jax.random.split(key)
    n = world.n_agents
    accel = jax.random.uniform(k_accel, (n,), minval=-0.5, maxval=1.0) * world.max_accel
    return jnp.stack([accel, 0.3 * jax.random.normal(k_steer, (n,))], axis=-1)


def mid_episode_states(
    world: CarWorld, episodes: int, steps: int, every: int, seed: int = 0
) -> tuple[CarState, jax.Array]:
    """Batched (states, proposed) sampled every `every` steps after WARMUP_STEPS."""
    shield = Shield(world, "mamps")

    def run(key: jax.Array) -> tuple[CarState, jax.Array]:
        def body(state: CarState, k: jax.Array) -> tuple[CarState, tuple[CarState, jax.Array]]:
            proposed = wander(world, state, k)
            actions, _ = shield(state, proposed)
            return world.step(state, actions), (state, proposed)

        keys = jax.random.split(key, steps + 1)
        _, (states, proposed) = jax.lax.scan(body, world.reset(keys[0]), keys[1:])
        return states, proposed

    states, proposed = jax.jit(jax.vmap(run))(jax.random.split(jax.random.key(seed), episodes))
    pick = slice(WARMUP_STEPS, steps, every)
    states, proposed = jax.tree.map(lambda x: x[:, pick], (states, proposed))
    return jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), (states, proposed))


def describe(world: CarWorld, states: CarState, proposed: jax.Array) -> str:
    _, info = jax.jit(jax.vmap(Shield(world, "mamps")))(states, proposed)
    v = np.asarray(states.agents[..., 2])
    intervened = ~np.asarray(info.use_learned).all(axis=1)
    return (
        f"{len(v)} states, speed mean {v.mean():.2f} / p90 {np.quantile(v, 0.9):.2f} / max "
        f"{v.max():.2f}, {np.mean(v > 0):.0%} of cars moving; MAMPS intervenes on "
        f"{intervened.mean():.0%}, {np.asarray(info.iterations).mean():.2f} checks/decision"
    )


def numpy_latency_us(world: CarWorld, states: CarState, proposed: jax.Array, count: int) -> float:
    """Median per-decision time of the literal NumPy Algorithm 1 (full-length checks)."""
    cars = ref.Cars(
        world.n_agents,
        world.n_obstacles,
        swept=world.safety == "swept",
        backup_policy=world.backup_name,
    )
    agents, obstacles = np.asarray(states.agents), np.asarray(states.obstacles)
    props = np.asarray(proposed)
    times = []
    for i in range(count):
        t0 = time.perf_counter()
        ref.decide(cars, [ref.mamps(cars, agents[i], props[i], obstacles[i])], obstacles[i : i + 1],
                   world.recovery_horizon)  # fmt: skip
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e6)


def check_parity(world: CarWorld, states: CarState, proposed: jax.Array) -> int:
    """Decisions of the JAX shield and the literal transcription agree on every state."""
    actions, info = jax.jit(jax.vmap(Shield(world, "mamps")))(states, proposed)
    cars = ref.Cars(
        world.n_agents,
        world.n_obstacles,
        swept=world.safety == "swept",
        backup_policy=world.backup_name,
    )
    agents, props = np.asarray(states.agents), np.asarray(proposed)
    obstacles = np.asarray(states.obstacles)  # the swerve backup steers away from them
    gens = [ref.mamps(cars, agents[i], props[i], obstacles[i]) for i in range(len(props))]
    want = ref.decide(cars, gens, obstacles, world.recovery_horizon)
    for i, w in enumerate(want):
        assert w != ref.DIVERGES and bool(info.certified[i]), i
        np.testing.assert_array_equal(np.asarray(info.use_learned[i]), w[0])
        np.testing.assert_array_equal(np.asarray(actions[i]), w[1])
    return len(want)


def interleaved_latency(
    shields: dict[str, Shield], states: CarState, proposed: jax.Array, calls: int
) -> dict[str, tuple[float, float]]:
    """Per shield, the median wall time and median calling-thread CPU time (us) of a batch-1
    decision, the shields taking turns call by call on the same states (so a change in the
    machine's load falls on all alike; the CPU time leaves out time spent descheduled)."""
    decide = {name: jax.jit(s) for name, s in shields.items()}
    count = proposed.shape[0]
    samples = [
        jax.block_until_ready(jax.tree.map(lambda a, i=i: jnp.asarray(a[i]), (states, proposed)))
        for i in range(count)
    ]
    for f in decide.values():
        for sample in samples[:50]:
            jax.block_until_ready(f(*sample))
    wall: dict[str, list[float]] = {name: [] for name in decide}
    cpu: dict[str, list[float]] = {name: [] for name in decide}
    for k in range(calls):
        sample = samples[k % count]
        for name, f in decide.items():
            w0, c0 = time.perf_counter(), time.thread_time()
            jax.block_until_ready(f(*sample))
            cpu[name].append(time.thread_time() - c0)
            wall[name].append(time.perf_counter() - w0)
    return {
        name: (float(np.median(wall[name]) * 1e6), float(np.median(cpu[name]) * 1e6))
        for name in decide
    }


def check_parity_with(
    reference: CarWorld, world: CarWorld, states: CarState, proposed: jax.Array
) -> int:
    """MAMPS decides the same (actions and info) for `world` and `reference` on every state."""
    got, want = (
        jax.jit(jax.vmap(Shield(w, "mamps")))(states, proposed) for w in (world, reference)
    )
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    return len(proposed)


@dataclasses.dataclass
class Table:
    rows: list[tuple[str, str, str, str]] = dataclasses.field(default_factory=list)

    def add(self, what: str, jax_value: str, numpy_value: str = "", note: str = "") -> None:
        self.rows.append((what, jax_value, numpy_value, note))
        print(f"  {what}: {jax_value} {numpy_value} {note}", file=sys.stderr, flush=True)

    def show(self) -> None:
        print("| measurement | JAX shield | literal NumPy | note |")
        print("|---|---|---|---|")
        for row in self.rows:
            print("| " + " | ".join(row) + " |")


def readme_loop(episodes: int, explain: bool = False) -> dict[str, np.ndarray]:
    """The README's shielding loop; the time of each shield decision (us).

    The loop is the README's, line for line (a few episodes with keys 0, 1, ...), except that
    the policy's proposal is computed before the timed calls. It times the README's
    `jax.jit(shield.actions)` (the actions alone), or with `explain` the README's other call,
    `jax.jit(shield)`, which returns `(actions, info)` (and the loop asserts
    `info.certified`). Each decision is timed twice,
    alternately: "waited", the call and `jax.block_until_ready` on its outputs (what every
    other row times; the wait walks the output pytree in Python, some tens of us at batch
    1); and "as written", the call alone, as the README makes it. The second counts only
    where every output was computed when the call returned (`jax.Array.is_ready`, true under
    synchronous dispatch; "not ready" counts the calls where it was not, then the row
    means nothing). A trivial jitted function of the same arguments, returning outputs of
    the same shapes, is timed the same two ways: the floor of any call here.
    """
    world = mamps.CarWorld(n_agents=4, n_obstacles=4)
    shield = mamps.Shield(world, method="mamps")
    decide = jax.jit(shield if explain else shield.actions)

    @jax.jit
    def trivial(state: CarState, proposed: jax.Array) -> Any:
        if not explain:
            return proposed + 1
        flags = state.invalid_action
        return proposed + 1, mamps.ShieldInfo(
            use_learned=flags, recoverable=~flags, certified=state.t >= 0, iterations=state.t
        )

    def my_policy(obs: jax.Array) -> jax.Array:
        return jnp.tile(jnp.array([1.0, 0.3]), (obs.shape[0], 1))

    def waited(fn: Any, *args: Any) -> tuple[float, Any]:
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        return time.perf_counter() - t0, out

    def as_written(fn: Any, *args: Any) -> tuple[float, Any]:
        t0 = time.perf_counter()
        out = fn(*args)
        return time.perf_counter() - t0, out

    timers = {"waited": waited, "as written": as_written}
    times: dict[str, list[float]] = {f"{w}{k}": [] for w in ("", "floor ") for k in timers}
    not_ready = 0
    for episode in range(episodes):
        state = world.reset(jax.random.key(episode))
        for t in range(300):
            proposed = my_policy(world.observe(state))
            order = list(timers) if t % 2 else list(reversed(timers))  # alternate which first
            for name in order:
                times[f"floor {name}"].append(timers[name](trivial, state, proposed)[0])
            for name in order:
                dt, out = timers[name](decide, state, proposed)
                times[name].append(dt)
                if name == "as written":
                    not_ready += not all(leaf.is_ready() for leaf in jax.tree.leaves(out))
            actions, info = out if explain else (out, None)
            state = world.step(state, actions)
            assert world.safe(state).all() and (info is None or info.certified)
    out = {k: np.asarray(v[1:]) * 1e6 for k, v in times.items()}  # the first call compiles
    out["not ready"] = np.asarray(not_ready)
    return out


def pytree_costs(world: CarWorld, calls: int) -> tuple[tuple[float, float], ...]:
    """Median us to flatten and to rebuild a `CarState` (a `mamps.records.record`) and the
    same fields as an `equinox.Module` (the alternative to a record), interleaved.

    jit does both for every argument and output of every call (the README loop's shield call
    flattens a state and rebuilds a `ShieldInfo`)."""
    import equinox as eqx

    class ModuleState(eqx.Module):
        agents: jax.Array
        goals: jax.Array
        obstacles: jax.Array
        t: jax.Array
        invalid_action: jax.Array
        slip: jax.Array
        steer: jax.Array | None

    state = world.reset(jax.random.key(0))
    module = ModuleState(*(getattr(state, f.name) for f in dataclasses.fields(state)))
    timed: dict[str, Any] = {}
    for name, tree in (("record", state), ("module", module)):
        leaves, treedef = jax.tree.flatten(tree)
        timed[f"{name} flatten"] = lambda tree=tree: jax.tree.flatten(tree)
        timed[f"{name} rebuild"] = lambda t=treedef, x=leaves: jax.tree.unflatten(t, x)
    us: dict[str, list[float]] = {k: [] for k in timed}
    for _ in range(10 * calls):
        for key, fn in timed.items():
            t0 = time.perf_counter()
            fn()
            us[key].append(time.perf_counter() - t0)
    med = {k: float(np.median(v)) * 1e6 for k, v in us.items()}
    return (med["record flatten"], med["record rebuild"]), (
        med["module flatten"],
        med["module rebuild"],
    )


README_PATHS: dict[str, dict[str, str]] = {
    "configure_cpu() defaults": {},
    "MAMPS_SMALL_LOOP_BYTES=0": {"MAMPS_SMALL_LOOP_BYTES": "0"},
    "MAMPS_ASYNC_DISPATCH=1": {"MAMPS_ASYNC_DISPATCH": "1"},
}
"""The README child's environments: `mamps.configure_cpu()`'s defaults, XLA's small-loop
threshold, JAX's default (asynchronous) dispatch."""


def readme_loop_states(world: CarWorld, episodes: int) -> tuple[CarState, jax.Array]:
    """The states and proposals the README loop meets (keys 0, 1, ...), as one batch."""
    shield = Shield(world, "mamps")
    proposed = jnp.tile(jnp.array([1.0, 0.3]), (world.n_agents, 1))

    def run(key: jax.Array) -> CarState:
        def body(state: CarState, _: None) -> tuple[CarState, CarState]:
            actions, _ = shield(state, proposed)
            return world.step(state, actions), state

        return jax.lax.scan(body, world.reset(key), None, length=300)[1]

    keys = jnp.stack([jax.random.key(e) for e in range(episodes)])
    states = jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), jax.jit(jax.vmap(run))(keys))
    return states, jnp.broadcast_to(proposed, (len(states.t), *proposed.shape))


def rollout_work(world: CarWorld, states: CarState, proposed: jax.Array) -> str:
    """What a decision simulates on `states`: checks per decision, and the backup steps of
    the first check's rollout (every agent learned, from the proposed step's next state)
    with the early decision and without it (where the work of the decision goes)."""
    from mamps.shield import backup_rollout
    from mamps.system import step_checks

    def first_check(state: CarState, p: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        nxt = world.step(state, p)
        ok, ok_stable = step_checks(world, state, nxt)
        early, full = (
            backup_rollout(world, nxt, ok, ok_stable, world.recovery_horizon, early=e).t
            for e in (True, False)
        )
        return Shield(world, "mamps")(state, p)[1].iterations, early, full

    checks, early, full = (np.asarray(a) for a in jax.jit(jax.vmap(first_check))(states, proposed))
    p10, p50, p90 = np.percentile(early, [10, 50, 90])
    return (
        f"{checks.mean():.2f} checks/decision; first check's rollout {early.mean():.0f} steps "
        f"(p10/p50/p90 {p10:.0f}/{p50:.0f}/{p90:.0f}), {full.mean():.0f} without the early "
        f"decision, of a horizon of {world.recovery_horizon}"
    )


def readme_child(calls: int, path: str, loop_only: bool) -> dict[str, Any]:
    """The README path in a fresh interpreter: `mamps.configure_cpu()` (under `path`'s
    environment) and nothing else."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("MAMPS_")}
    env.pop("XLA_FLAGS", None)
    env.update(README_PATHS[path])
    command = [sys.executable, __file__, "--readme-child", "--calls", str(calls)]
    out = subprocess.run(
        command + (["--loop-only"] if loop_only else []),
        check=True,
        capture_output=True,
        text=True,
        env=env,
    )
    result: dict[str, Any] = json.loads(out.stdout.strip().splitlines()[-1])
    return result


def run_readme_child(calls: int, loop_only: bool) -> None:
    """Child process: the README loop (and the benchmark states), as JSON on stdout."""
    loop = readme_loop(episodes=3)
    explained = readme_loop(episodes=3, explain=True)
    loop["not ready"] = loop["not ready"] + explained.pop("not ready")
    loop.update({f"info {k}": v for k, v in explained.items()})
    result: dict[str, Any] = {
        "async": bool(jax.config.values["jax_cpu_enable_async_dispatch"]),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "not_ready": int(loop.pop("not ready")),
        "calls": len(loop["as written"]) + len(loop["info as written"]) + 2,  # + the compiles
    }
    for key, us in loop.items():
        result[key] = {"median": float(np.median(us)), "p99": float(np.percentile(us, 99))}
    if not loop_only:
        world4 = CarWorld(n_agents=4, n_obstacles=4)
        readme_states, readme_proposed = readme_loop_states(world4, episodes=3)
        replayed = interleaved_latency(
            {"fast": Shield(world4, "mamps"), "plain": Shield(plain(world4), "mamps")},
            readme_states,
            readme_proposed,
            calls,
        )
        states4, proposed4 = mid_episode_states(world4, episodes=16, steps=300, every=10)
        med, p99 = decision_latency(Shield(world4, "mamps"), states4, proposed4, calls)
        result["readme_replayed"] = {"fast": replayed["fast"][0], "plain": replayed["plain"][0]}
        result["states"] = {"median": med, "p99": p99}
    print(json.dumps(result))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--calls", type=int, default=5000, help="timed calls per latency row")
    parser.add_argument("--quick", action="store_true", help="skip N=64 and exact at N=8")
    parser.add_argument("--readme-runs", type=int, default=3,
                        help="fresh interpreters per README-loop environment")  # fmt: skip
    parser.add_argument("--readme-child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--loop-only", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.readme_child:  # the README path: its loop's own mamps.configure_cpu()
        mamps.configure_cpu()
        run_readme_child(args.calls, args.loop_only)
        return
    # The synchronous path, whatever the environment asks: before any computation.
    mamps.configure_cpu(async_dispatch=False)

    world4 = CarWorld(n_agents=4, n_obstacles=4)
    states4, proposed4 = mid_episode_states(world4, episodes=16, steps=300, every=10)
    shield4 = Shield(world4, "mamps")

    print(f"# benchmarks/shield.py on {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}, jax {jax.__version__}, "
          f"default horizon {world4.recovery_horizon}, swept safety", file=sys.stderr)  # fmt: skip
    print(f"N=4 M=4 states: {describe(world4, states4, proposed4)}", file=sys.stderr)
    checked = check_parity(world4, states4, proposed4)
    print(f"parity with the literal transcription: {checked} decisions agree", file=sys.stderr)
    table = Table()

    med, p99 = decision_latency(shield4, states4, proposed4, args.calls)
    np_med = numpy_latency_us(world4, states4, proposed4, count=40)
    note = f"{np_med / med:.0f}x faster"
    table.add("mamps N=4 M=4, batch 1, median / p99 (us)", f"{med:.1f} / {p99:.1f}",
              f"{np_med:.0f} (median)", note)  # fmt: skip
    # The README path: fresh interpreters, alternating the environments `--readme-runs` times
    # (the shared machine drifts; each run's median is one sample).
    runs: dict[str, list[dict[str, Any]]] = {path: [] for path in README_PATHS}
    for run in range(args.readme_runs):
        for path in README_PATHS:
            runs[path].append(readme_child(args.calls, path, loop_only=run > 0))
    base = float(np.median([r["waited"]["median"] for r in runs["configure_cpu() defaults"]]))
    for path, results in runs.items():
        first = results[0]
        assert first["async"] == (path == "MAMPS_ASYNC_DISPATCH=1"), first

        def median(key: str, stat: str = "median", results: list = results) -> float:
            return float(np.median([r[key][stat] for r in results]))

        loop, p99, floor = median("waited"), median("waited", "p99"), median("floor waited")
        note = (
            f"median of {len(results)} interpreters"
            if not README_PATHS[path]
            else f"{loop / base:.2f}x the defaults' time"
        )
        table.add(f"README loop, fresh interpreter, {path}, waited (us)",
                  f"{loop:.1f} / {p99:.1f}", "", note)  # fmt: skip
        not_ready = sum(r["not_ready"] for r in results)
        calls = sum(r["calls"] for r in results)
        if not_ready:
            written = f"n/a: outputs not ready on return in {not_ready} of {calls} calls"
        else:
            written = f"{median('as written'):.1f} / {median('as written', 'p99'):.1f}"
        table.add(f"README loop, fresh interpreter, {path}, as written (us)", written, "",
                  "the call alone; its outputs were computed when it returned")  # fmt: skip
        table.add(f"a trivial jitted call of the same arguments there, {path} (us)",
                  f"{floor:.1f} waited, {median('floor as written'):.1f} as written", "",
                  "the floor of any call in that loop")  # fmt: skip
        info_loop, info_floor = median("info as written"), median("info floor as written")
        table.add(f"README loop with info (jax.jit(shield)), {path}, as written (us)",
                  f"{info_loop:.1f} / {median('info as written', 'p99'):.1f}", "",
                  f"{info_loop - median('as written'):+.1f} us for the 4 info arrays; "
                  f"a trivial call with them {info_floor:.1f}")  # fmt: skip
        table.add(f"these states, fresh interpreter, {path} (us)",
                  f"{first['states']['median']:.1f} / {first['states']['p99']:.1f}")  # fmt: skip
        fast, slow = first["readme_replayed"]["fast"], first["readme_replayed"]["plain"]
        note = f"without the fast paths {slow:.1f} ({slow / fast:.2f}x)"
        table.add(f"README loop's states replayed, fresh interpreter, {path} (us)",
                  f"{fast:.1f}", "", note)  # fmt: skip
    record_us, module_us = pytree_costs(world4, args.calls)
    table.add("a CarState crossing a call: flatten / rebuild (us)",
              f"{record_us[0]:.2f} / {record_us[1]:.2f}", "",
              f"as an equinox.Module of the same fields: {module_us[0]:.2f} / "
              f"{module_us[1]:.2f}")  # fmt: skip
    loop_states, loop_proposed = readme_loop_states(world4, episodes=3)
    table.add("README loop's states: the work of a decision", "", "",
              rollout_work(world4, loop_states, loop_proposed))  # fmt: skip
    plain4 = plain(world4)
    same = check_parity_with(plain4, world4, states4, proposed4)
    pair = interleaved_latency(
        {"fast": Shield(world4, "mamps"), "plain": Shield(plain4, "mamps")},
        states4,
        proposed4,
        args.calls,
    )
    (f_wall, f_cpu), (p_wall, p_cpu) = pair["fast"], pair["plain"]
    table.add("mamps N=4 M=4, fast paths / without, interleaved: wall median (us)",
              f"{f_wall:.1f} / {p_wall:.1f}", "", f"{p_wall / f_wall:.2f}x; "
              f"{same} decisions identical")  # fmt: skip
    table.add("the same, CPU time of the calling thread, median (us)",
              f"{f_cpu:.1f} / {p_cpu:.1f}", "", f"{p_cpu / f_cpu:.2f}x")  # fmt: skip
    for method in ("naive", "none"):
        m_med, m_p99 = decision_latency(Shield(world4, method), states4, proposed4, args.calls)
        table.add(f"{method} N=4 M=4, batch 1 (us)", f"{m_med:.1f} / {m_p99:.1f}")
    brake4 = dataclasses.replace(world4, backup_policy="brake")
    b_med, b_p99 = decision_latency(Shield(brake4, "mamps"), states4, proposed4, args.calls)
    table.add("mamps N=4 M=4, the paper's brake backup (us)", f"{b_med:.1f} / {b_p99:.1f}", "",
              f"the default ({world4.backup_name}) takes {med / b_med:.2f}x as long")  # fmt: skip

    batch = 1024
    big4, bigprop4 = mid_episode_states(world4, episodes=64, steps=180, every=10, seed=1)
    big4, bigprop4 = jax.tree.map(lambda x: x[:batch], (big4, bigprop4))
    batched = jax.jit(jax.vmap(shield4))
    jax.block_until_ready(batched(big4, bigprop4))
    best = min(_timed(batched, big4, bigprop4) for _ in range(5))
    table.add(f"mamps N=4 M=4, batch {batch} (decisions/s)", f"{batch / best:,.0f}", "",
              f"{best * 1e3:.1f} ms per batch")  # fmt: skip

    sizes = [(16, 8, 1.6)] + ([] if args.quick else [(64, 16, 3.2)])
    for n, m, half in sizes:
        world = CarWorld(n_agents=n, n_obstacles=m, arena_half_width=half)
        states, proposed = mid_episode_states(world, episodes=2, steps=300, every=14)
        print(f"N={n} M={m} states: {describe(world, states, proposed)}", file=sys.stderr)
        calls = max(200, args.calls // (4 if n <= 16 else 25))
        med, p99 = decision_latency(Shield(world, "mamps"), states, proposed, calls)
        np_med = numpy_latency_us(world, states, proposed, count=5 if n <= 16 else 2)
        table.add(f"mamps N={n} M={m} arena {half}, batch 1 (us)", f"{med:.0f} / {p99:.0f}",
                  f"{np_med:.0f}")  # fmt: skip

    for n in (4,) + (() if args.quick else (8,)):
        world = CarWorld(n_agents=n, n_obstacles=4, arena_half_width=1.0 if n <= 4 else 1.2)
        states, proposed = mid_episode_states(world, episodes=2, steps=300, every=14)
        calls = max(200, args.calls // (5 if n <= 4 else 25))
        med, p99 = decision_latency(Shield(world, "exact"), states, proposed, calls)
        table.add(f"exact N={n} M=4, batch 1 (us)", f"{med:.0f} / {p99:.0f}", "",
                  f"{2**n} configurations per decision")  # fmt: skip
    table.show()


def _timed(fn, *args) -> float:
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - t0


if __name__ == "__main__":
    main()
