"""Tests of the shield: parity with a literal transcription, Theorem 1, Fig. 2, edge cases."""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import math
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import reference_shield as ref
from crowds import crowded_states
from mamps import CarState, CarWorld, scenarios, shield
from mamps.cars import BACKUP_POLICIES, BACKUPS
from mamps.checker import check_system
from mamps.shield import Shield, is_recoverable
from memories import steering_memory

MODES = ("swept", "sampled")
REFERENCE_BACKUP = "brake"
"""The transcription's backup: the paper's (full braking, straight)."""
PARITY_STATES = 1000
SWERVE_PARITY_STATES = 300
OBSTACLES = 3
DECISION_BLOCK = 100
"""States per call of a compiled decision program (`run_jax`)."""
SLOW = pytest.mark.slow


STATELESS_BACKUPS = tuple(b for b in BACKUP_POLICIES if not BACKUPS[b].memory)
"""The backups without a steering memory, for the cases whose states have none; the
committed and planned backups have their own cases (parity with the transcription, whose
states carry the memory as a fifth column; Theorem 1 at N = 4; `check_system`)."""


def modes_and_backups(
    fast: tuple[str, str] = ("swept", "swerve"), extra: tuple[tuple[str, str], ...] = ()
) -> list:
    """Every (safety, backup) pair of the stateless backups and the `extra` pairs, all but
    `fast` marked slow (default: the default world)."""
    pairs = [(safety, backup) for backup in STATELESS_BACKUPS for safety in MODES]
    return [
        pytest.param(safety, backup, marks=() if (safety, backup) == fast else SLOW)
        for safety, backup in [*pairs, *extra]
    ]


THEOREM_CASES = [(n, b) for b in STATELESS_BACKUPS for n in (2, 4, 8)] + [
    (4, "committed"),
    (4, "planned"),
]
"""(N, backup) of the Theorem 1 episodes (the backups with a memory at N = 4 only): each is
one compiled program; the parity tests cover N = 3 and 6 decision by decision."""


# --------------------------------------------------------------------------- random states


@functools.cache
def random_states(seed: int, n: int, m: int, count: int) -> dict[str, np.ndarray]:
    """Crowded, moving states of the kind a shield meets: 95% recoverable, 5% not.

    Positions by rejection (every contact distance respected, so the start is safe); speeds
    25% at rest, 5% at max_speed, the rest uniform in [0, 1.5]; half the cars head at their
    nearest agent or obstacle (with noise); the cars that the literal Algorithm 2 (swept)
    finds irrecoverable are then stopped. 95% are drawn among the stopped-and-checked states
    that are recoverable, 5% among the irrecoverable states as first drawn. Proposed actions reach
    beyond the action box and 5% of the agents propose NaN or inf.
    """
    cars = ref.Cars(n_agents=n, n_obstacles=m, swept=True)
    want = {True: count - count // 20, False: count // 20}
    horizon = CarWorld(backup_policy="brake").recovery_horizon
    kept: dict[bool, list[dict[str, np.ndarray]]] = {True: [], False: []}
    for round_ in range(100):
        pool = _candidate_states(seed * 1000 + round_, n, m, count)
        agents, obstacles = pool["agents"], pool["obstacles"]
        rec0 = ref.is_recoverable(cars, agents, agents, obstacles, horizon)
        repaired = dict(pool, agents=agents.copy())
        repaired["agents"][..., 2] = np.where(rec0, agents[..., 2], 0)  # stop the doomed cars
        rec = ref.is_recoverable(cars, repaired["agents"], repaired["agents"], obstacles, horizon)
        for kind, source, ok in ((True, repaired, rec), (False, pool, rec0)):
            have = sum(len(part["agents"]) for part in kept[kind])
            rows = np.flatnonzero(ok.all(axis=-1) == kind)[: want[kind] - have]
            kept[kind].append({key: val[rows] for key, val in source.items()})
        if all(sum(len(p["agents"]) for p in kept[k]) == want[k] for k in want):
            break
    parts = kept[True] + kept[False]
    states = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
    order = np.random.default_rng(seed).permutation(count)
    return {key: val[order] for key, val in states.items()}


def _candidate_states(seed: int, n: int, m: int, count: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    clear = CarWorld().agent_clearance
    obstacles = rng.uniform(-0.8, 0.8, (count, m, 2))
    pos = np.zeros((count, n, 2))
    for b in range(count):
        for i in range(n):
            while True:
                p = rng.uniform(-0.8, 0.8, 2)
                others = np.concatenate([pos[b, :i], obstacles[b]])
                if np.all(np.linalg.norm(others - p, axis=-1) >= clear):
                    break
            pos[b, i] = p
    kind = rng.uniform(size=(count, n))
    speed = np.where(kind < 0.25, 0.0, np.where(kind < 0.3, 3.0, rng.uniform(0, 1.5, (count, n))))
    others = np.concatenate([pos[:, None, :, :].repeat(n, 1), obstacles[:, None].repeat(n, 1)], 2)
    rel = others - pos[:, :, None, :]  # (B, N, N + M, 2)
    dist = np.linalg.norm(rel, axis=-1) + np.eye(n, n + m)[None] * 1e9
    near = np.take_along_axis(rel, dist.argmin(-1)[..., None, None], axis=2)[:, :, 0]
    aim = np.arctan2(near[..., 1], near[..., 0]) + rng.normal(0, 0.3, (count, n))
    heading = np.where(rng.uniform(size=(count, n)) < 0.5, aim, rng.uniform(-np.pi, np.pi))
    agents = np.stack([pos[..., 0], pos[..., 1], speed, heading], axis=-1)
    proposed = np.stack(
        [rng.uniform(-2, 2, (count, n)), rng.uniform(-1.2, 1.2, (count, n))], axis=-1
    )
    broken = rng.uniform(size=(count, n)) < 0.05
    proposed[broken, rng.integers(0, 2)] = rng.choice([np.nan, np.inf, -np.inf])
    f32 = np.float32
    return {
        "agents": agents.astype(f32),
        "goals": rng.uniform(-0.9, 0.9, (count, n, 2)).astype(f32),
        "obstacles": obstacles.astype(f32),
        "proposed": proposed.astype(f32),
    }


def with_memory(states: dict[str, np.ndarray], seed: int = 0) -> dict[str, np.ndarray]:
    """`states` with a committed world's steering memory as the agents' fifth column (the
    transcription's layout): full lock either way, 0 or inside the lock, a quarter each."""
    count, n = states["agents"].shape[:2]
    world = CarWorld(
        n_agents=n, n_obstacles=states["obstacles"].shape[1], backup_policy="committed"
    )
    memory = steering_memory(world, (count, n), seed, between=True)
    assert memory is not None
    return dict(states, agents=np.concatenate([states["agents"], memory[..., None]], axis=-1))


def as_state(agents: jax.Array, goals: jax.Array, obstacles: jax.Array) -> CarState:
    """A CarState of the transcription's agents: (N, 4), or (N, 5) with the committed
    backup's steering memory as the fifth column."""
    return CarState(
        agents=agents[:, :4],
        goals=goals,
        obstacles=obstacles,
        t=jnp.asarray(0, jnp.int32),
        invalid_action=jnp.zeros(agents.shape[0], bool),
        steer=agents[:, 4] if agents.shape[1] == 5 else None,
    )


@functools.cache
def batched_decisions(
    n: int, m: int, safety: str, methods: tuple[str, ...], backup: str
) -> Callable:
    """One compiled program: every method in `methods`, vmapped over a batch of states."""
    world = CarWorld(n_agents=n, n_obstacles=m, safety=safety, backup_policy=backup)
    shields = {name: Shield(world, method=name) for name in methods}

    def decide(agents, goals, obstacles, proposed):
        state = as_state(agents, goals, obstacles)
        out = {}
        for name, sh in shields.items():
            actions, info = sh(state, proposed)
            out[name] = {"actions": actions, **info._asdict()}
        return out

    return jax.jit(jax.vmap(decide))


def run_jax(
    states: dict[str, np.ndarray],
    safety: str,
    methods: tuple[str, ...],
    backup: str = REFERENCE_BACKUP,
) -> dict:
    """The decisions of `methods` on `states`, by blocks of `DECISION_BLOCK` states (the last
    padded by repeating its last state): one compiled program per world and methods, whatever
    the number of states."""
    count, n = states["agents"].shape[:2]
    fn = batched_decisions(n, states["obstacles"].shape[1], safety, methods, backup)
    keys = ("agents", "goals", "obstacles", "proposed")
    blocks = []
    for start in range(0, count, DECISION_BLOCK):
        rows = np.minimum(np.arange(start, start + DECISION_BLOCK), count - 1)
        blocks.append(jax.device_get(fn(*(states[key][rows] for key in keys))))
    return jax.tree.map(lambda *x: np.concatenate(x)[:count], *blocks)


def reference_cars(n: int, m: int, safety: str, backup: str) -> ref.Cars:
    return ref.Cars(n_agents=n, n_obstacles=m, swept=safety == "swept", backup_policy=backup)


def run_reference(
    states: dict[str, np.ndarray], safety: str, algorithm: Callable, backup: str = REFERENCE_BACKUP
) -> list:
    n, m = states["agents"].shape[1], states["obstacles"].shape[1]
    world = reference_cars(n, m, safety, backup)
    horizon = CarWorld(backup_policy=backup).recovery_horizon  # the JAX shield's default
    gens = (
        algorithm(world, x, u, z)
        for x, u, z in zip(states["agents"], states["proposed"], states["obstacles"], strict=True)
    )
    return ref.decide(world, gens, states["obstacles"], horizon)


# --------------------------------------------------------------------------- parity


INTERVENED: dict[tuple[int, str], float] = {}


def assert_parity(
    states: dict[str, np.ndarray], safety: str, backup: str = REFERENCE_BACKUP
) -> tuple[dict, int]:
    """MAMPS, naive and none agree with the transcription on every state; (got, diverged)."""
    count, n = states["agents"].shape[:2]
    got = run_jax(states, safety, ("none", "naive", "mamps"), backup)
    want_mamps = run_reference(states, safety, ref.mamps, backup)
    want_naive = run_reference(states, safety, ref.naive, backup)
    cars = reference_cars(n, states["obstacles"].shape[1], safety, backup)
    diverged = 0
    for k in range(count):
        g = {name: {key: val[k] for key, val in got[name].items()} for name in got}
        if want_mamps[k] == ref.DIVERGES:
            diverged += 1
            assert not g["mamps"]["certified"]
            assert not g["mamps"]["use_learned"].any()
            want = cars.backup(states["agents"][k], states["obstacles"][k])
            np.testing.assert_array_equal(g["mamps"]["actions"], want)
        else:
            b, actions, checks = want_mamps[k]
            assert g["mamps"]["certified"], k
            np.testing.assert_array_equal(g["mamps"]["use_learned"], b, err_msg=f"state {k}")
            np.testing.assert_array_equal(g["mamps"]["actions"], actions, err_msg=f"state {k}")
            assert g["mamps"]["iterations"] == checks, k
        assert 1 <= g["mamps"]["iterations"] <= n + 1
        b, actions, certified = want_naive[k]
        np.testing.assert_array_equal(g["naive"]["use_learned"], b, err_msg=f"state {k}")
        np.testing.assert_array_equal(g["naive"]["actions"], actions, err_msg=f"state {k}")
        assert g["naive"]["certified"] == certified, k
        np.testing.assert_array_equal(g["none"]["actions"], states["proposed"][k])
    return got, diverged


@pytest.mark.slow
@pytest.mark.parametrize("safety", MODES)
@pytest.mark.parametrize("n", [2, 3, 4, 6])
def test_mamps_and_naive_match_the_literal_transcription(n: int, safety: str) -> None:
    states = random_states(seed=n, n=n, m=OBSTACLES, count=PARITY_STATES)
    got, diverged = assert_parity(states, safety)
    # the decisions are not trivial: MAMPS intervenes often, partially, and sometimes fails
    intervened = ~got["mamps"]["use_learned"].all(axis=1)
    partial = got["mamps"]["use_learned"].any(axis=1) & intervened
    INTERVENED[n, safety] = float(intervened.mean())
    print(
        f"N={n} {safety}: MAMPS intervened in {intervened.mean():.1%} of states, partially in "
        f"{partial.mean():.1%}; all-backup failed in {diverged / PARITY_STATES:.1%}"
    )
    assert 0.15 < intervened.mean() < 0.9
    assert partial.mean() > 0.05
    assert 0 < diverged < 0.2 * PARITY_STATES
    # the ordering of the methods where both certify
    kept = {name: got[name]["use_learned"].sum(axis=1) for name in ("naive", "mamps")}
    both = got["naive"]["certified"] & got["mamps"]["certified"]
    assert (kept["mamps"][both] >= kept["naive"][both]).all()


@pytest.mark.slow
@pytest.mark.parametrize(("n", "safety"), [(3, "sampled"), (4, "swept")])
def test_committed_decisions_match_the_transcription(n: int, safety: str) -> None:
    # The committed backup with a steering memory (full lock either way, 0, or inside the
    # lock, a quarter each), transcribed as the agents' fifth column.
    states = with_memory(random_states(seed=n, n=n, m=OBSTACLES, count=SWERVE_PARITY_STATES))
    memory = states["agents"][..., 4]
    world = CarWorld(n_agents=n, n_obstacles=OBSTACLES, backup_policy="committed")
    got, diverged = assert_parity(states, safety, backup="committed")
    intervened = ~got["mamps"]["use_learned"].all(axis=1)
    assert (
        0.1 < intervened.mean() < 0.9
        and (got["mamps"]["use_learned"].any(axis=1) & intervened).any()
    )
    # the memory decides: where a held full lock differs from what the swerve would steer
    swerve = reference_cars(n, OBSTACLES, safety, "swerve")
    on_backup = ~got["mamps"]["use_learned"]
    want_swerve = swerve.backup(states["agents"][..., :4], states["obstacles"])[..., 1]
    steering = got["mamps"]["actions"][..., 1]
    held = np.abs(memory) == np.float32(world.max_steer)
    np.testing.assert_array_equal(steering[on_backup & held], memory[on_backup & held])
    assert (steering != want_swerve)[on_backup & held].mean() > 0.1
    np.testing.assert_array_equal(steering[on_backup & ~held], want_swerve[on_backup & ~held])
    print(
        f"N={n} {safety} committed: MAMPS intervened in {intervened.mean():.1%} of states; "
        f"all-backup failed in {diverged / len(intervened):.1%}"
    )


@pytest.mark.slow
@pytest.mark.parametrize(("n", "safety"), [(3, "sampled"), (4, "swept")])
def test_planned_decisions_match_the_transcription(n: int, safety: str) -> None:
    # The planned backup with a plan in the memory (full lock either way, 0, or inside the
    # lock, a quarter each), transcribed as the agents' fifth column: the backup steers the
    # plan, and a car that executes the learned action plans from the state before the step.
    states = with_memory(random_states(seed=n, n=n, m=OBSTACLES, count=SWERVE_PARITY_STATES))
    memory = states["agents"][..., 4]
    got, diverged = assert_parity(states, safety, backup="planned")
    intervened = ~got["mamps"]["use_learned"].all(axis=1)
    assert (
        0.1 < intervened.mean() < 0.9
        and (got["mamps"]["use_learned"].any(axis=1) & intervened).any()
    )
    on_backup = ~got["mamps"]["use_learned"]
    steering = got["mamps"]["actions"][..., 1]
    np.testing.assert_array_equal(steering[on_backup], memory[on_backup])
    print(
        f"N={n} {safety} planned: MAMPS intervened in {intervened.mean():.1%} of states; "
        f"all-backup failed in {diverged / len(intervened):.1%}"
    )


@pytest.mark.slow
@pytest.mark.parametrize(("n", "safety"), [(3, "sampled"), (4, "swept")])
def test_swerve_decisions_match_the_transcription(n: int, safety: str) -> None:
    # The same parity with the swerve backup, transcribed in tests/reference_shield.py
    # (the states were drawn recoverable under the brake; under the swerve they are a mix too).
    states = random_states(seed=n, n=n, m=OBSTACLES, count=SWERVE_PARITY_STATES)
    got, diverged = assert_parity(states, safety, backup="swerve")
    intervened = ~got["mamps"]["use_learned"].all(axis=1)
    partial = got["mamps"]["use_learned"].any(axis=1) & intervened
    on_backup = ~got["mamps"]["use_learned"]
    steering = got["mamps"]["actions"][..., 1][on_backup]
    print(
        f"N={n} {safety} swerve: MAMPS intervened in {intervened.mean():.1%} of states, "
        f"partially in {partial.mean():.1%}; all-backup failed in {diverged / len(intervened):.1%}"
        f"; {np.mean(steering != 0):.1%} of the backup actions steer"
    )
    assert 0.1 < intervened.mean() < 0.9 and partial.mean() > 0.05
    assert 0.5 < np.mean(np.abs(steering) == np.float32(math.pi / 4)) < 1
    assert np.all((steering == 0) | (np.abs(steering) == np.float32(math.pi / 4)))


def grazing_states(seed: int, count: int) -> dict[str, np.ndarray]:
    """Two fast cars passing each other about one contact distance apart, a third far off.

    Their closest approach often falls between two samples, where only swept safety sees it.
    """
    rng = np.random.default_rng(seed)
    gap = rng.uniform(0.05, 0.6, count)  # along the lanes
    offset = rng.uniform(0.205, 0.225, count)  # across the lanes; the contact distance is 0.22
    turn = rng.uniform(-np.pi, np.pi, count)
    centre = rng.uniform(-0.2, 0.2, (count, 2))
    local = np.stack([np.stack([-gap / 2, 0 * gap], -1), np.stack([gap / 2, offset], -1)], 1)
    rot = np.stack([np.stack([np.cos(turn), -np.sin(turn)], -1),
                    np.stack([np.sin(turn), np.cos(turn)], -1)], 1)  # fmt: skip
    pos = np.einsum("bij,bkj->bki", rot, local) + centre[:, None]
    heading = np.stack([turn, turn + np.pi], -1)
    speed = rng.uniform(2.5, 3.0, (count, 2))
    pair = np.concatenate([pos, speed[..., None], heading[..., None]], -1)
    third = np.broadcast_to(np.array([0.85, 0.85, 0.0, 0.0]), (count, 1, 4))
    obstacles = np.broadcast_to(np.array([[-0.9, -0.9], [0.9, -0.9], [-0.9, 0.9]]), (count, 3, 2))
    proposed = np.stack([rng.uniform(-2, 2, (count, 3)), rng.uniform(-0.3, 0.3, (count, 3))], -1)
    f32 = np.float32
    return {
        "agents": np.concatenate([pair, third], 1).astype(f32),
        "goals": np.zeros((count, 3, 2), f32),
        "obstacles": obstacles.astype(f32),
        "proposed": proposed.astype(f32),
    }


@pytest.mark.slow
def test_swept_safety_sees_contacts_between_samples_and_matches_the_transcription() -> None:
    states = grazing_states(seed=3, count=300)
    swept, _ = assert_parity(states, "swept")
    sampled, _ = assert_parity(states, "sampled")
    differ = (swept["mamps"]["use_learned"] != sampled["mamps"]["use_learned"]).any(axis=1)
    assert differ.mean() > 0.05  # 9% with this seed
    # for the same configuration, swept-recoverable implies sampled-recoverable
    eta_swept, eta_sampled = swept["none"]["recoverable"], sampled["none"]["recoverable"]
    assert (eta_swept <= eta_sampled).all() and (eta_swept < eta_sampled).any()


@pytest.mark.slow
@pytest.mark.parametrize(
    ("n", "safety", "backup"),
    [
        (2, "sampled", "brake"),
        pytest.param(3, "swept", "brake", marks=SLOW),
        pytest.param(4, "swept", "brake", marks=SLOW),
        pytest.param(3, "swept", "swerve", marks=SLOW),
        pytest.param(3, "swept", "committed", marks=SLOW),
    ],
)
def test_exact_matches_equation_1_and_keeps_at_least_as_many_as_mamps(
    n: int, safety: str, backup: str
) -> None:
    states = random_states(seed=100 + n, n=n, m=OBSTACLES, count=200)
    if backup == "committed":
        states = with_memory(states, seed=n)
    got = run_jax(states, safety, ("mamps", "exact"), backup)
    want = run_reference(states, safety, ref.exact, backup)
    for k, (b, actions, certified) in enumerate(want):
        assert got["exact"]["certified"][k] == certified, k
        np.testing.assert_array_equal(got["exact"]["use_learned"][k], b, err_msg=f"state {k}")
        np.testing.assert_array_equal(got["exact"]["actions"][k], actions, err_msg=f"state {k}")
    assert (got["exact"]["iterations"] == 2**n).all()
    both = got["exact"]["certified"] & got["mamps"]["certified"]
    kept_exact = got["exact"]["use_learned"].sum(axis=1)
    kept_mamps = got["mamps"]["use_learned"].sum(axis=1)
    assert (kept_exact[both] >= kept_mamps[both]).all()
    assert (got["exact"]["certified"] >= got["mamps"]["certified"]).all()


def test_exact_configuration_order_is_documented_rule() -> None:
    for n in (1, 2, 3, 5):
        got = shield.exact_configurations(n)
        assert got.shape == (2**n, n)
        np.testing.assert_array_equal(got, np.array(ref.exact_order(n)))
        assert not got[-1].any() and got[0].all()


# --------------------------------------------------------------------------- Algorithm 2


def full_length_check(world: CarWorld, state: CarState, horizon: int) -> jax.Array:
    """Algorithm 2 without the early exit: all horizon - 1 steps, always."""

    def body(carry, _):
        x, safe, rec = carry
        nxt = world.step(x, world.backup(x))
        safe = safe & world.safe_step(x, nxt)
        return (nxt, safe, rec | (safe & world.stable(nxt))), None

    safe0 = world.safe(state)
    init = (state, safe0, safe0 & world.stable(state))
    (_, _, rec), _ = jax.lax.scan(body, init, None, length=horizon - 1)
    return rec


@pytest.mark.slow
@pytest.mark.parametrize(("safety", "backup"), modes_and_backups())
def test_is_recoverable_early_exit_equals_full_length_and_reference(
    safety: str, backup: str
) -> None:
    n, m = 4, OBSTACLES
    world = CarWorld(n_agents=n, n_obstacles=m, safety=safety, backup_policy=backup)
    states = random_states(seed=7, n=n, m=m, count=300)
    batch = jax.vmap(as_state)(states["agents"], states["goals"], states["obstacles"])
    cars = reference_cars(n, m, safety, backup)
    horizons = tuple(sorted({1, 2, 60, 121, world.recovery_horizon}))  # 242 for the swerve

    def both(state: CarState) -> dict:
        return {
            h: (is_recoverable(world, state, h), full_length_check(world, state, h))
            for h in horizons
        }

    got = jax.tree.map(np.asarray, jax.jit(jax.vmap(both))(batch))
    for horizon, (fast, full) in got.items():
        np.testing.assert_array_equal(fast, full)
        lit = ref.is_recoverable(
            cars, states["agents"], states["agents"], states["obstacles"], horizon
        )
        np.testing.assert_array_equal(fast, lit)
    assert 0.5 < np.asarray(fast).mean() < 1  # a mix of recoverable and not


@pytest.mark.slow
def test_default_horizon_is_the_fewest_states_that_stop_a_car_at_max_speed() -> None:
    world = CarWorld(n_agents=1, n_obstacles=0, backup_policy="brake")
    assert world.recovery_horizon == 121  # 120 float32 braking steps from 3.0, plus x_0
    assert Shield(world).horizon == 121
    assert Shield(world, horizon=120).horizon == 120
    state = world.make_state(np.array([[0.0, 0.0, 3.0, 0.0]]), np.zeros((1, 2)), np.zeros((0, 2)))
    flat_out = jnp.asarray([[1.0, 0.0]])  # keeps v = 3.0 in the next state
    for horizon, kept in ((121, True), (120, False)):
        _, info = Shield(world, horizon=horizon)(state, flat_out)
        assert bool(info.use_learned[0]) == kept
        assert bool(info.certified)
    # The swerve's default horizon covers its slowest profile: full braking to
    # swerve_slow_speed, then a quarter of it while steering (tests/test_world.py).
    assert Shield(CarWorld(n_agents=1, n_obstacles=0)).horizon == 242
    assert Shield(CarWorld(n_agents=1, n_obstacles=0, swerve_decel_fraction=1.0)).horizon == 121


# --------------------------------------------------------------------------- Theorem 1

STEPS = 300
EPISODES = 8


def world_for(n: int, backup: str) -> CarWorld:
    return CarWorld(
        n_agents=n,
        n_obstacles=OBSTACLES,
        arena_half_width=1.0 if n <= 4 else 1.3,
        backup_policy=backup,
    )


def policies(world: CarWorld, state: CarState, key: jax.Array, which: jax.Array) -> jax.Array:
    """0 random, 1 adversarial (full throttle at the nearest other agent), 2 adversarial + NaN."""
    n = world.n_agents
    k_accel, k_steer, k_nan = jax.random.split(key, 3)
    accel = jax.random.uniform(k_accel, (n,), minval=-0.5, maxval=1.5)
    random = jnp.stack([accel, jax.random.uniform(k_steer, (n,), minval=-1.0, maxval=1.0)], -1)
    p = state.positions
    d = jnp.sum((p[None] - p[:, None]) ** 2, -1) + jnp.eye(n) * 1e9
    target = p[jnp.argmin(d, axis=1)] - p
    turn = jnp.arctan2(target[:, 1], target[:, 0]) - state.headings
    turn = jnp.arctan2(jnp.sin(turn), jnp.cos(turn))
    adversarial = jnp.stack([jnp.full(n, 5.0), 3.0 * turn], axis=-1)  # beyond the action box
    nan = jnp.where(jax.random.uniform(k_nan, (n, 1)) < 0.3, jnp.nan, adversarial)
    return jnp.select([which == 0, which == 1], [random, adversarial], nan)


@functools.cache
def episodes(n: int, backup: str) -> Callable:
    """keys (E,), policy id -> per-episode (shielded unsafe, all certified, unshielded unsafe)."""
    world = world_for(n, backup)
    sh = Shield(world, method="mamps")

    def one(key, which):
        start = world.reset(key)

        def shielded(state, t):
            proposed = policies(world, state, jax.random.fold_in(key, t), which)
            actions, info = sh(state, proposed)
            nxt = world.step(state, actions)
            return nxt, (world.safe_step(state, nxt), info.certified)

        def unshielded(state, t):
            nxt = world.step(state, policies(world, state, jax.random.fold_in(key, t), which))
            return nxt, world.safe_step(state, nxt)

        _, (safe, certified) = jax.lax.scan(shielded, start, jnp.arange(STEPS))
        _, free = jax.lax.scan(unshielded, start, jnp.arange(STEPS))
        return ~safe.all(), certified.all(), ~free.all()

    return jax.jit(jax.vmap(one, in_axes=(0, None)))


@pytest.mark.slow
@pytest.mark.parametrize(("n", "backup"), THEOREM_CASES)
@settings(max_examples=3, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1), which=st.sampled_from([0, 1, 2]))
def test_theorem_1_shielded_episodes_are_never_unsafe(
    n: int, backup: str, seed: int, which: int
) -> None:
    keys = jax.random.split(jax.random.key(seed), EPISODES)
    unsafe, certified, _ = jax.tree.map(np.asarray, episodes(n, backup)(keys, which))
    assert not unsafe.any()
    assert certified.all()


@pytest.mark.slow
@pytest.mark.parametrize(("n", "backup"), THEOREM_CASES)
def test_the_same_policies_collide_without_the_shield(n: int, backup: str) -> None:
    keys = jax.random.split(jax.random.key(1), EPISODES)
    for which in (0, 1, 2):
        unsafe, certified, free_unsafe = jax.tree.map(np.asarray, episodes(n, backup)(keys, which))
        assert free_unsafe.any(), which
        assert not unsafe.any() and certified.all()


# --------------------------------------------------------------------------- Fig. 2


@pytest.mark.slow
@pytest.mark.parametrize(("safety", "backup_policy"), modes_and_backups(fast=("swept", "brake")))
def test_fig2_naive_stops_everyone_mamps_switches_two(safety: str, backup_policy: str) -> None:
    world = CarWorld(n_agents=3, n_obstacles=3, safety=safety, backup_policy=backup_policy)
    state, proposed = scenarios.fig2_state(world), scenarios.fig2_actions(world)
    backup = world.backup(state)
    assert world.safe(state).all()
    # the lane cars' backup: straight, or swerving left (the obstacle, or the car in front,
    # dead ahead; with float32 pi it lies a hair to their right)
    swerve = world.max_steer if backup_policy == "swerve" else 0.0
    np.testing.assert_array_equal(backup[:, 1], np.float32([0.0, swerve, swerve]))
    # the configurations MAMPS walks through, checked one by one with the `none` method
    # (b, eta restricted to the agents b keeps learned); in the second the middle car, on the
    # backup, is run into by the right one (both are in that contact, but only the right is
    # learned)
    walk = [([1, 1, 1], [1, 0, 1]), ([1, 0, 1], [1, 0, 0]), ([1, 0, 0], [1, 0, 0])]
    configs = jnp.asarray([b for b, _ in walk], bool)

    @jax.jit
    def decide(state: CarState, proposed: jax.Array) -> dict:
        walked = jax.vmap(
            lambda b: Shield(world, "none")(state, jnp.where(b[:, None], proposed, backup))[1]
        )(configs)
        out = {name: Shield(world, name)(state, proposed) for name in ("naive", "mamps", "exact")}
        return {"walk": walked, **out}

    got = decide(state, proposed)
    for k, (b, eta) in enumerate(walk):
        b = np.array(b, bool)
        np.testing.assert_array_equal(got["walk"].recoverable[k] & b, np.array(eta, bool))
        assert bool(got["walk"].certified[k]) == (b.sum() == 1)
    actions, info = got["naive"]
    assert not info.use_learned.any() and info.certified
    np.testing.assert_array_equal(actions, backup)
    actions, info = got["mamps"]
    np.testing.assert_array_equal(info.use_learned, [True, False, False])
    assert info.certified and info.iterations == 3
    np.testing.assert_array_equal(actions, jnp.stack([proposed[0], backup[1], backup[2]]))
    _, info = got["exact"]
    np.testing.assert_array_equal(info.use_learned, [True, False, False])


def test_fig2_layout_under_the_brake_is_the_euler_braking_distances() -> None:
    # The layout search lands where the closed form puts it: the obstacle (short + long) / 2
    # beyond the clearance, the gap (long - short) / 2, where short and long are the distances
    # the middle car (speed 1) covers braking from now and from one step later.
    world = CarWorld(n_agents=3, n_obstacles=3, backup_policy="brake")
    dt, dv = world.dt, world.max_accel * world.dt

    def braking_distance(v_next: float) -> float:
        travel, v = 1.0 * dt, v_next  # the first step moves at the current speed
        while v > 0:
            travel, v = travel + v * dt, v - dv
        return travel

    short, long = braking_distance(1.0 - dv), braking_distance(1.0 + dv)
    assert (short, long) == pytest.approx((0.5125, 0.563125), abs=1e-9)
    state = scenarios.fig2_state(world)
    to_obstacle = float(state.agents[1, 0] - state.obstacles[0, 0])
    gap = float(state.agents[2, 0] - state.agents[1, 0])
    assert to_obstacle == pytest.approx(world.obstacle_clearance + (short + long) / 2, abs=3e-6)
    assert gap == pytest.approx(world.agent_clearance + (long - short) / 2, abs=3e-6)


def test_fig2_rejects_other_worlds() -> None:
    with pytest.raises(ValueError, match="n_agents=3"):
        scenarios.fig2_state(CarWorld(n_agents=4))


# --------------------------------------------------------------------------- liveness


@functools.cache
def goal_seeker(backup: str) -> tuple[CarWorld, Callable]:
    """One car, one obstacle: start -> 300 MAMPS-shielded steps of full throttle at the goal.

    The policy accelerates fully and steers at twice its heading error to the goal (clipped
    by the world). Returns per step: the agent's state, reached, step-safe, certified.
    """
    world = CarWorld(n_agents=1, n_obstacles=1, backup_policy=backup)
    sh = Shield(world, "mamps")

    def policy(state: CarState) -> jax.Array:
        to_goal = state.goals - state.positions
        error = jnp.arctan2(to_goal[:, 1], to_goal[:, 0]) - state.headings
        error = jnp.arctan2(jnp.sin(error), jnp.cos(error))
        return jnp.stack([jnp.full(1, world.max_accel), 2.0 * error], axis=-1)

    def step(state: CarState, _: None) -> tuple[CarState, tuple[jax.Array, ...]]:
        actions, info = sh(state, policy(state))
        nxt = world.step(state, actions)
        return nxt, (nxt.agents[0], world.reached(nxt)[0], world.safe_step(state, nxt)[0],
                     info.certified)  # fmt: skip

    @jax.jit
    def episode(start: CarState) -> tuple[jax.Array, ...]:
        return jax.lax.scan(step, start, None, length=300)[1]

    return world, episode


def test_straight_braking_deadlocks_in_front_of_an_obstacle_and_the_swerve_gets_past() -> None:
    # A car at speed 1 drives straight at an obstacle 1.0 ahead, towards a goal 0.6 beyond it
    # and 0.08 to its left (the straight line to it passes 0.05 from the obstacle's centre, well
    # inside the clearance 0.22). Under the brake the shield stops it facing the obstacle at
    # the clearance, where every forward proposal is refused and a car at rest cannot turn: it
    # never moves again. Under the swerve it stops turned away, drives on and reaches the goal.
    outcome = {}
    for backup in STATELESS_BACKUPS:
        world, episode = goal_seeker(backup)
        start = world.make_state(
            np.array([[-1.0, 0.0, 1.0, 0.0]]), np.array([[0.6, 0.08]]), np.array([[0.0, 0.0]])
        )
        agent, reached, safe, certified = jax.tree.map(np.asarray, episode(start))
        assert safe.all() and certified.all(), backup
        outcome[backup] = agent, reached
    agent, reached = outcome["brake"]
    assert not reached.any()
    assert np.all(agent[-100:] == agent[-1]) and agent[-1, 2] == 0  # at rest, 100 steps on
    to_obstacle = -agent[-1, :2]  # the obstacle is at the origin
    distance = np.linalg.norm(to_obstacle)
    assert CarWorld().obstacle_clearance <= distance < CarWorld().obstacle_clearance + 0.005
    heading = np.array([np.cos(agent[-1, 3]), np.sin(agent[-1, 3])])
    assert heading @ to_obstacle / distance > np.cos(0.3)  # facing it
    agent, reached = outcome["swerve"]
    assert reached.any()
    assert np.argmax(reached) < 100  # 44 steps


# --------------------------------------------------------------------------- edge cases


def irrecoverable_starts(backup: str) -> tuple[CarWorld, list[CarState]]:
    world = CarWorld(n_agents=3, n_obstacles=1, backup_policy=backup)
    goals = np.zeros((3, 2))
    overlap = world.make_state(
        np.array([[0.0, 0.0, 0.0, 0.0], [0.05, 0.0, 0.0, 0.0], [0.6, 0.6, 0.0, 0.0]]),
        goals,
        np.array([[-0.7, -0.7]]),
    )
    rushing = world.make_state(
        np.array([[0.0, 0.0, 3.0, 0.0], [-0.6, 0.6, 0.0, 0.0], [0.6, 0.6, 1.0, 1.0]]),
        goals,
        # 0.3 ahead of a car that needs 1.8 to stop braking straight; swerving, it turns on a
        # circle of radius L / tan(max_steer) = 0.1, but its first step is straight (0.075)
        # and its second cuts within the clearance
        np.array([[0.3, 0.0]]),
    )
    return world, [overlap, rushing]


@pytest.mark.parametrize("backup", STATELESS_BACKUPS)
@pytest.mark.parametrize("method", ["naive", "mamps", "exact"])
def test_irrecoverable_start_returns_backup_uncertified(method: str, backup: str) -> None:
    world, starts = irrecoverable_starts(backup)
    proposed = jnp.asarray([[1.0, 0.0]] * 3)  # straight on: only the backup could help, too late
    decide = jax.jit(Shield(world, method))
    for case, state in enumerate(starts):
        actions, info = decide(state, proposed)
        assert not info.certified, case
        assert not info.use_learned.any()
        np.testing.assert_array_equal(actions, world.backup(state))
        assert info.iterations <= (8 if method == "exact" else 3 + 1)
        assert not info.recoverable.all()


def test_nan_proposal_gets_the_backup_and_out_of_range_is_simulated_clipped() -> None:
    world = CarWorld(n_agents=3, n_obstacles=1)
    state = world.make_state(
        np.array([[0.0, 0.0, 1.0, 0.0], [-0.6, 0.6, 0.5, 0.0], [0.6, 0.6, 1.0, 1.0]]),
        np.zeros((3, 2)),
        np.array([[-0.7, -0.7]]),
    )
    sh = jax.jit(Shield(world, "mamps"))
    wild = jnp.asarray([[7.0, 3.0], [-4.0, -2.0], [0.3, 0.1]])
    actions, info = sh(state, wild)
    clipped_actions, clipped_info = sh(
        state, jnp.clip(wild, -jnp.asarray([1, math.pi / 4]), jnp.asarray([1, math.pi / 4]))
    )
    np.testing.assert_array_equal(info.use_learned, clipped_info.use_learned)
    assert info.use_learned.all() and info.certified
    np.testing.assert_array_equal(actions, wild)  # returned as proposed; the world clips
    assert not np.array_equal(clipped_actions, actions)
    actions, info = sh(state, wild.at[1, 0].set(jnp.nan))
    np.testing.assert_array_equal(info.use_learned, [True, False, True])
    assert info.certified and info.iterations == 2
    np.testing.assert_array_equal(actions[1], world.backup(state)[1])
    actions, info = Shield(world, "none")(state, wild.at[1, 0].set(jnp.nan))
    assert not info.recoverable[1] and not info.certified
    assert jnp.isnan(actions[1, 0])  # `none` hands the proposal on unchanged


def test_the_readme_loop_executes_only_states_the_shield_certified() -> None:
    """The README's loop, as written: the shield (`shield.actions`, and `shield` for why), the
    eager `world.step` and a third program (`is_recoverable`) are compiled separately, and XLA
    may contract a * b + c into an FMA in one and not in another. Every executed next state
    must still be one the shield certified: recoverable for every agent (Theorem 1's inductive
    step, across programs); and the two shield programs decide alike."""
    world = CarWorld(n_agents=4, n_obstacles=4)
    shield = Shield(world, method="mamps")
    decide, explain = jax.jit(shield.actions), jax.jit(shield)
    recoverable = jax.jit(lambda s: is_recoverable(world, s))
    proposed = jnp.tile(jnp.array([1.0, 0.3]), (world.n_agents, 1))  # the README's policy
    intervened = 0
    for episode in range(2):
        state = world.reset(jax.random.key(episode))
        for _ in range(world.episode_steps):
            actions = decide(state, proposed)
            explained, info = explain(state, proposed)
            np.testing.assert_array_equal(actions, explained)
            state = world.step(state, actions)
            assert bool(info.certified) and bool(world.safe(state).all())
            assert bool(recoverable(state).all())
            intervened += int(not info.use_learned.all())
    print(f"intervened at {intervened} of {2 * world.episode_steps} steps")
    assert intervened > 50  # the full-throttle cars need the shield often


@pytest.mark.slow
def test_shield_actions_is_the_first_output_under_jit_vmap_and_scan() -> None:
    world = CarWorld(n_agents=3)
    shield = Shield(world, method="mamps")
    states = jax.vmap(world.reset)(jax.random.split(jax.random.key(3), 4))
    proposed = jnp.tile(jnp.array([1.0, 0.6]), (4, 3, 1))
    both = jax.jit(jax.vmap(shield))(states, proposed)[0]
    np.testing.assert_array_equal(jax.jit(jax.vmap(shield.actions))(states, proposed), both)

    def run(state: CarState, fn: Callable[..., jax.Array]) -> jax.Array:
        def body(s: CarState, _: None) -> tuple[CarState, jax.Array]:
            a = fn(s, proposed[0])
            return world.step(s, a), a

        return jax.lax.scan(body, state, None, length=40)[1]

    first = jax.tree.map(lambda x: x[0], states)
    np.testing.assert_array_equal(
        jax.jit(run, static_argnums=1)(first, shield.actions),
        jax.jit(run, static_argnums=1)(first, lambda s, p: shield(s, p)[0]),
    )


def test_shield_is_jittable_and_vmappable_over_states() -> None:
    # the batch shape of the test above: its compiled program serves
    world = CarWorld(n_agents=3)
    sh = Shield(world)
    keys = jax.random.split(jax.random.key(0), 4)
    states = jax.vmap(world.reset)(keys)
    proposed = jnp.ones((4, 3, 2))
    actions, info = jax.jit(jax.vmap(sh))(states, proposed)
    assert actions.shape == (4, 3, 2) and info.use_learned.shape == (4, 3)
    assert info.certified.shape == (4,) and info.iterations.dtype == jnp.int32
    one, one_info = jax.jit(sh)(jax.tree.map(lambda x: x[2], states), proposed[2])
    np.testing.assert_array_equal(one, actions[2])
    np.testing.assert_array_equal(one_info.use_learned, info.use_learned[2])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"method": "greedy"}, "method='greedy' is unknown"),
        ({"horizon": 0}, "horizon=0 is invalid"),
        ({"horizon": -3}, "horizon=-3 is invalid"),
        ({"horizon": 2.5}, "horizon=2.5 is invalid"),
        ({"horizon": True}, "horizon=True is invalid"),
    ],
)
def test_bad_arguments_raise_before_compiling(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        Shield(CarWorld(), **kwargs)


def test_exact_refuses_too_many_agents_and_wrong_shapes_are_refused() -> None:
    big = CarWorld(n_agents=shield.EXACT_MAX_AGENTS + 1, n_obstacles=0, arena_half_width=3.0)
    with pytest.raises(ValueError, match="N <= 12"):
        Shield(big, method="exact")
    with pytest.raises(ValueError, match="does not implement"):
        Shield(object())  # type: ignore[arg-type]
    world = CarWorld(n_agents=3)
    with pytest.raises(ValueError, match="proposed has shape"):
        Shield(world)(world.reset(jax.random.key(0)), jnp.zeros((2, 2)))


def test_shield_depends_on_the_protocol_only() -> None:
    tree = ast.parse(inspect.getsource(shield))
    imported = {
        alias.name if isinstance(node, ast.Import) else node.module
        for node in ast.walk(tree)
        if isinstance(node, ast.Import | ast.ImportFrom)
        for alias in node.names
    }
    assert "mamps.cars" not in imported and "mamps" not in imported
    assert "mamps.system" in imported


class Line:
    """A non-car system: N unit-mass carts on a line, state (N, 2) [position, velocity].

    Safe: at least 1 from every other cart; stable: at rest and safe; backup: brake (|a| <= 1
    towards zero velocity, exactly to zero when slow). Its state is a bare array, not a CarState.
    """

    n_agents = 3
    action_dim = 1
    # |v| <= 2, dv = 0.05 per step: 40 steps in exact arithmetic, but 0.05 is not a float32
    # power of two and braking from 2 lands on 0 only after 41 (check_system reports it)
    recovery_horizon = 42

    def step(self, state: jax.Array, actions: jax.Array) -> jax.Array:
        a = jnp.clip(jnp.nan_to_num(actions[:, 0], nan=0.0), -1.0, 1.0)
        v = jnp.clip(state[:, 1] + 0.05 * a, -2.0, 2.0)
        return jnp.stack([state[:, 0] + 0.05 * state[:, 1], v], axis=-1)

    def safe(self, state: jax.Array) -> jax.Array:
        d = jnp.abs(state[:, None, 0] - state[None, :, 0]) + jnp.eye(self.n_agents) * 9
        return jnp.all(d >= 1.0, axis=1)

    def safe_step(self, state: jax.Array, next_state: jax.Array) -> jax.Array:
        return self.safe(next_state)

    def stable(self, state: jax.Array) -> jax.Array:
        return (state[:, 1] == 0) & self.safe(state)

    def backup(self, state: jax.Array) -> jax.Array:
        return jnp.clip(-state[:, 1:] / 0.05, -1.0, 1.0)


def test_any_system_of_the_protocol_is_shielded() -> None:
    system = Line()
    sh = Shield(system, "mamps")

    @jax.jit
    def episode(key: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        def shielded(state, k):
            actions, info = sh(state, policy(k))
            nxt = system.step(state, actions)
            return nxt, (system.safe(nxt), info.certified)

        def unshielded(state, k):
            nxt = system.step(state, policy(k))
            return nxt, system.safe(nxt)

        start = jnp.asarray([[-1.5, 0.0], [0.0, 0.0], [1.5, 0.0]])
        keys = jax.random.split(key, 400)
        _, (safe, certified) = jax.lax.scan(shielded, start, keys)
        _, free = jax.lax.scan(unshielded, start, keys)
        return safe, certified, free

    def policy(k: jax.Array) -> jax.Array:  # the outer carts close in, the middle one dithers
        middle = jax.random.uniform(k, (1,), minval=-3.0, maxval=3.0)
        return jnp.stack([jnp.ones(1), middle, -jnp.ones(1)])

    safe, certified, free = episode(jax.random.key(0))
    assert safe.all() and certified.all()
    assert not free.all()  # the same actions unshielded collide
    assert isinstance(system, shield.MultiAgentSystem)


# ----------------------------------------------------------------------------- check_system


def moving_car_states(world: CarWorld, seed: int, count: int) -> CarState:
    """Crowded, moving car states (from `random_states`), batched as a CarState."""
    raw = random_states(seed, world.n_agents, world.n_obstacles, count)
    states = jax.vmap(as_state)(
        *(jnp.asarray(raw[k], jnp.float32) for k in ("agents", "goals", "obstacles"))
    )
    memory = steering_memory(world, (count, world.n_agents), seed)
    return states if memory is None else dataclasses.replace(states, steer=jnp.asarray(memory))


@pytest.mark.slow
@pytest.mark.parametrize(("safety", "backup"), modes_and_backups(extra=(("swept", "committed"),)))
def test_check_system_passes_the_car_world(safety: str, backup: str) -> None:
    # crowded and moving (a quarter of the cars at rest, 5% at max_speed), the same crowds
    # at rest (every car stable, most with something ahead to swerve from), resets, and
    # resets at any speed and heading, many cars doomed (one batch: check_system compiles
    # one program per world and batch shape). check_system also compares the early
    # decision `recovers_within` with the full rollout on each (test_fast_paths: a wrong one
    # is caught).
    world = CarWorld(n_agents=4, n_obstacles=4, safety=safety, backup_policy=backup)
    moving = moving_car_states(world, 3, 128)
    at_rest = eqx.tree_at(lambda s: s.agents, moving, moving.agents.at[..., 2].set(0.0))
    resets = jax.vmap(world.reset)(jax.random.split(jax.random.key(0), 32))
    crowded, _ = crowded_states(world, 200, seed=6)
    states = jax.tree.map(lambda *x: jnp.concatenate(x), moving, at_rest, resets, crowded)
    assert jax.vmap(world.stable)(at_rest).all()
    assert check_system(world, states) == {"states": 488, "agent_states": 1952}
    steering = np.asarray(jax.vmap(world.backup)(at_rest)[..., 1])
    if backup != "brake":
        assert world.recovery_horizon == 242  # check_system's default horizon
        assert np.mean(steering != 0) > 0.5  # most of the cars have something ahead
    else:
        assert not steering.any()


def test_check_system_passes_the_line() -> None:
    line = Line()
    starts = jnp.asarray([[[-1.5, v], [0.0, -v], [1.5, 0.5 * v]] for v in (0.0, 1.0, 2.0, -2.0)])
    assert check_system(line, starts)["agent_states"] == 12


class ShortHorizon(CarWorld):
    @property
    def recovery_horizon(self) -> int:
        return 60  # braking from 3.0 takes 120 steps (under the brake)


class StableAnywhere(Line):
    def stable(self, state: jax.Array) -> jax.Array:
        return state[:, 1] == 0  # forgets "and safe"


class StepAlwaysSafe(Line):
    def safe_step(self, state: jax.Array, next_state: jax.Array) -> jax.Array:
        return jnp.ones(self.n_agents, bool)


class NeverStops(Line):
    def backup(self, state: jax.Array) -> jax.Array:
        return jnp.ones((self.n_agents, 1))  # accelerates: a stopped cart drives off


class WrongShape(Line):
    def backup(self, state: jax.Array) -> jax.Array:
        return jnp.zeros(self.n_agents)


@pytest.mark.slow
def test_check_system_names_each_broken_assumption() -> None:
    world = ShortHorizon(n_agents=3, n_obstacles=2, backup_policy="brake")
    with pytest.raises(ValueError, match=r"neither unsafe nor stable after 60 backup states"):
        check_system(world, moving_car_states(world, 4, 64))
    check_system(world, moving_car_states(world, 4, 64), horizon=121)  # long enough
    overlap = jnp.asarray([[[0.0, 0.0], [0.5, 0.0], [3.0, 0.0]]])  # carts 0 and 1 too close
    with pytest.raises(ValueError, match=r"stable but not safe: 2 of 3 agent-states"):
        check_system(StableAnywhere(), overlap)
    closing = jnp.asarray([[[0.0, 1.0], [1.02, -1.0], [3.0, 0.0]]])
    with pytest.raises(ValueError, match="safe_step true but the next state unsafe"):
        check_system(StepAlwaysSafe(), closing)
    apart = jnp.asarray([[[-3.0, 0.0], [0.0, 0.0], [3.0, 0.0]], [[-3.0, 1.0], [0.0, 1], [3.0, 1]]])
    with pytest.raises(ValueError, match="all stable, but not after") as err:
        check_system(NeverStops(), apart)
    assert "neither unsafe nor stable" in str(err.value)  # both named, with counts
    with pytest.raises(ValueError, match=r"backup returned float32\[3\]; it must be a float"):
        check_system(WrongShape(), apart)
    with pytest.raises(ValueError, match="Line.safe failed on the first of the given states"):
        check_system(Line(), jnp.zeros(3))  # three scalars, not a batch of states
    with pytest.raises(ValueError, match="leading axis"):
        check_system(Line(), {"a": jnp.zeros((2, 3, 2)), "b": jnp.zeros((3, 3, 2))})
