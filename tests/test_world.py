"""Tests of the car world: validation, reset, dynamics, safety, determinism."""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mamps import CarState, CarWorld, Shield
from mamps.cars import BACKUP_POLICIES, PLACEMENT_DENSITY
from mamps.geometry import segment_within as _segment_within
from memories import steering_memory

# ----------------------------------------------------------------------------- helpers


def min_half_width(n_agents: int, n_obstacles: int, **kwargs: float) -> float:
    """The smallest arena half-width `CarWorld` accepts (mirrors its density rule)."""
    w = CarWorld(**kwargs)  # defaults for the radii
    clearance = max(w.agent_clearance, w.obstacle_clearance, 2 * w.obstacle_radius)
    covered = (n_agents + n_obstacles) * math.pi * clearance**2
    return math.sqrt(covered / PLACEMENT_DENSITY) / 2 + max(w.robot_radius, w.obstacle_radius)


@functools.cache
def batch_reset(world: CarWorld) -> Callable[[jax.Array], CarState]:
    """A jit-compiled `vmap(world.reset)`, compiled once per configuration."""
    return jax.jit(jax.vmap(world.reset))


def random_states(world: CarWorld, seed: int, count: int) -> CarState:
    """`count` random states (batched leaves, no placement rules), speeds anywhere in
    [0, max_speed] with the clip edges pinned: agent 0 at rest, the last at max_speed."""
    rng = np.random.default_rng(seed)
    n, m, w = world.n_agents, world.n_obstacles, world.arena_half_width
    pos = rng.uniform(-w, w, (count, n, 2))
    v = rng.uniform(0.0, world.max_speed, (count, n))
    v[:, 0], v[:, -1] = 0.0, world.max_speed
    th = rng.uniform(-10.0, 10.0, (count, n))
    agents = np.concatenate([pos, v[..., None], th[..., None]], axis=-1)
    steer = steering_memory(world, (count, n), seed, between=True)
    return CarState(
        agents=jnp.asarray(agents, jnp.float32),
        goals=jnp.asarray(rng.uniform(-w, w, (count, n, 2)), jnp.float32),
        obstacles=jnp.asarray(rng.uniform(-w, w, (count, m, 2)), jnp.float32),
        t=jnp.zeros(count, jnp.int32),
        invalid_action=jnp.zeros((count, n), bool),
        steer=None if steer is None else jnp.asarray(steer),
    )


def index(state: CarState, b: int | slice) -> CarState:
    """Element (or slice) b of a batched state."""
    return jax.tree.map(lambda a: a[b], state)


def with_agents(state: CarState, agents: jax.Array) -> CarState:
    return eqx.tree_at(lambda s: s.agents, state, agents)


def random_actions(world: CarWorld, seed: int, shape: tuple[int, ...]) -> np.ndarray:
    """float32 actions up to twice the limits, so both clip edges are hit often."""
    lim = np.array([world.max_accel, world.max_steer])
    return (np.random.default_rng(seed).uniform(-2.0, 2.0, (*shape, 2)) * lim).astype(np.float32)


def literal_step(world: CarWorld, agents: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """The world's Euler step (clipping, NaN as the brake), one agent at a time in float64."""
    out = []
    for (x, y, v, theta), (accel, steer) in zip(agents.tolist(), actions.tolist(), strict=True):
        if not (math.isfinite(accel) and math.isfinite(steer)):
            accel, steer = -world.max_accel, 0.0
        a = min(max(accel, -world.max_accel), world.max_accel)
        d = min(max(steer, -world.max_steer), world.max_steer)
        out.append(
            [
                x + v * math.cos(theta) * world.dt,
                y + v * math.sin(theta) * world.dt,
                min(max(v + a * world.dt, 0.0), world.max_speed),
                theta + (v / world.wheelbase) * math.tan(d) * world.dt,
            ]
        )
    return np.array(out)


def trees_equal(a: object, b: object) -> bool:
    """Bit-for-bit equality of two pytrees of arrays."""
    leaves_a, leaves_b = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(leaves_a) == len(leaves_b) and all(
        np.array_equal(np.asarray(x), np.asarray(y))
        for x, y in zip(leaves_a, leaves_b, strict=True)
    )


def rollout(world: CarWorld, key: jax.Array, steps: int) -> CarState:
    """Reset with `key`, then `steps` random actions; returns the stacked states."""
    k_reset, k_act = jax.random.split(key)
    lim = jnp.array([world.max_accel, world.max_steer])
    actions = jax.random.uniform(k_act, (steps, world.n_agents, 2), minval=-2, maxval=2) * lim

    def body(s: CarState, a: jax.Array) -> tuple[CarState, CarState]:
        s = world.step(s, a)
        return s, s

    return jax.lax.scan(body, world.reset(k_reset), actions)[1]


# ----------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    ("kwargs", "value"),
    [
        ({"n_agents": 0}, "n_agents=0"),
        ({"n_agents": -2}, "n_agents=-2"),
        ({"n_agents": 2.5}, "n_agents=2.5"),
        ({"n_obstacles": -1}, "n_obstacles=-1"),
        ({"arena_half_width": -1.0}, "arena_half_width=-1.0"),
        ({"arena_half_width": 0.0}, "arena_half_width=0.0"),
        ({"dt": 0.0}, "dt=0.0"),
        ({"dt": float("nan")}, "dt=nan"),
        ({"wheelbase": -0.1}, "wheelbase=-0.1"),
        ({"max_accel": -1.0}, "max_accel=-1.0"),
        ({"max_steer": -0.5}, "max_steer=-0.5"),
        ({"max_steer": 2.0}, "max_steer=2.0"),
        ({"max_speed": 0.0}, "max_speed=0.0"),
        ({"robot_radius": -0.1}, "robot_radius=-0.1"),
        ({"obstacle_radius": -0.1}, "obstacle_radius=-0.1"),
        ({"goal_radius": -0.05}, "goal_radius=-0.05"),
        ({"margin": -0.01}, "margin=-0.01"),
        ({"bonus_radius": float("inf")}, "bonus_radius=inf"),
        ({"bonus_weight": -1.0}, "bonus_weight=-1.0"),
        ({"collision_weight": -1.0}, "collision_weight=-1.0"),
        ({"safety": "exact"}, "safety='exact'"),
        ({"backup_policy": "nosuch"}, "backup_policy='nosuch'"),
        (
            {"backup_policy": "Brake"},
            'backup_policy=\'Brake\' is invalid: it must be "auto" or "brake"',
        ),
        ({"swerve_decel_fraction": 0.0}, "swerve_decel_fraction=0.0 is invalid: it must be in"),
        ({"swerve_decel_fraction": 1.5}, "swerve_decel_fraction=1.5"),
        ({"swerve_decel_fraction": float("nan")}, "swerve_decel_fraction=nan"),
        ({"swerve_slow_speed": -1.0}, "swerve_slow_speed=-1.0"),
        ({"episode_steps": 0}, "episode_steps=0"),
        ({"n_agents": 64, "n_obstacles": 16}, "arena_half_width=1.0"),
        ({"arena_half_width": 0.1}, "arena_half_width=0.1"),
        ({"n_agents": 8, "n_obstacles": 8}, "arena_half_width >= "),
    ],
)
def test_config_errors_name_the_value(kwargs: dict[str, object], value: str) -> None:
    with pytest.raises(ValueError, match=value.replace("+", r"\+")):
        CarWorld(**kwargs)  # type: ignore[arg-type]


def test_smallest_accepted_arena_matches_the_message() -> None:
    need = min_half_width(64, 16)
    CarWorld(n_agents=64, n_obstacles=16, arena_half_width=need * 1.001)
    with pytest.raises(ValueError, match=f"{need:.3f}"):
        CarWorld(n_agents=64, n_obstacles=16, arena_half_width=need * 0.999)


@pytest.mark.parametrize(
    ("agents", "goals", "obstacles", "match"),
    [
        (np.zeros((2, 4)), np.zeros((3, 2)), np.zeros((3, 2)), r"agents has shape \(2, 4\)"),
        (np.zeros((3, 3)), np.zeros((3, 2)), np.zeros((3, 2)), r"agents has shape \(3, 3\)"),
        (np.zeros((3, 4)), np.zeros((3,)), np.zeros((3, 2)), r"goals has shape \(3,\)"),
        (np.zeros((3, 4)), np.zeros((3, 2)), np.zeros((4, 2)), r"obstacles has shape \(4, 2\)"),
        (np.full((3, 4), np.nan), np.zeros((3, 2)), np.zeros((3, 2)), "agents holds non-finite"),
        (np.zeros((3, 4)), np.full((3, 2), np.inf), np.zeros((3, 2)), "goals holds non-finite"),
        (np.array([[0, 0, -1.0, 0]] * 3), np.zeros((3, 2)), np.zeros((3, 2)), "speeds"),
        (np.array([[0, 0, 3.5, 0]] * 3), np.zeros((3, 2)), np.zeros((3, 2)), "speeds"),
    ],
)
def test_make_state_errors(
    agents: np.ndarray, goals: np.ndarray, obstacles: np.ndarray, match: str
) -> None:
    with pytest.raises(ValueError, match=match):
        CarWorld().make_state(agents, goals, obstacles)


@pytest.mark.parametrize("shape", [(1, 2), (3, 3), (2,), (4, 2), (3, 2, 1)])
def test_step_rejects_wrong_action_shape(shape: tuple[int, ...]) -> None:
    world = CarWorld()
    state = world.reset(jax.random.key(0))
    with pytest.raises(ValueError, match=r"actions has shape"):
        world.step(state, jnp.zeros(shape))
    with pytest.raises(ValueError, match=r"actions has shape"):
        jax.jit(world.step)(state, jnp.zeros(shape))


@pytest.mark.parametrize(
    ("other", "field"),
    [
        (CarWorld(n_agents=2, n_obstacles=3), "agents"),
        (CarWorld(n_agents=3, n_obstacles=2), "obstacles"),
        (CarWorld(n_agents=3, n_obstacles=3, backup_policy="committed"), "steer"),
    ],
)
def test_a_state_of_another_world_is_refused_by_name(other: CarWorld, field: str) -> None:
    """Every state-taking method (eager, jitted, and through the shield) names the field;
    a state of the same world, and a batch of them where a method broadcasts, still pass."""
    world = CarWorld(n_agents=3, n_obstacles=3, backup_policy="committed")
    state = other.reset(jax.random.key(0))
    if field == "steer":  # the same N and M, but a steering memory of another length
        state = eqx.tree_at(lambda s: s.steer, state, jnp.zeros(4))
    match = rf"state\.{field} has shape .*; this world \(n_agents=3, n_obstacles=3\) needs"
    calls = [
        lambda s: world.step(s, jnp.zeros((3, 2))),
        world.backup,
        world.safe,
        lambda s: world.safe_step(s, s),
        world.stable,
        world.observe,
        world.reached,
        jax.jit(world.safe),
        lambda s: jax.jit(Shield(world, method="mamps"))(s, jnp.zeros((3, 2))),
    ]
    for call in calls:
        with pytest.raises(ValueError, match=match):
            call(state)
    own = world.reset(jax.random.key(0))
    assert bool(world.safe(own).all())
    batch = jax.vmap(world.reset)(jax.random.split(jax.random.key(1), 2))
    assert world.reached(batch).shape == (2, 3)


# ----------------------------------------------------------------------------- reset


def check_reset_batch(world: CarWorld, states: CarState, own_check: bool = True) -> None:
    """Every state of a batch is a valid start: float32 numpy checks, and `world.stable`."""
    agents, goals, obstacles = (
        np.asarray(a) for a in (states.agents, states.goals, states.obstacles)
    )
    b, n, m = agents.shape[0], world.n_agents, world.n_obstacles
    assert agents.shape == (b, n, 4) and goals.shape == (b, n, 2)
    assert obstacles.shape == (b, m, 2)
    assert np.all(agents[..., 2] == 0)
    assert np.all(np.abs(agents[..., 3]) <= np.pi)
    assert np.all(np.asarray(states.t) == 0) and not np.any(states.invalid_action)
    lim = world.arena_half_width
    for arr in (agents[..., :2], goals, obstacles):
        assert np.all(np.abs(arr) <= lim)
    if own_check:
        assert np.all(jax.jit(jax.vmap(world.stable))(states))

    def pair_dist_sq(a: np.ndarray, c: np.ndarray) -> np.ndarray:
        return np.sum((a[:, :, None] - c[:, None]) ** 2, axis=-1)

    off = ~np.eye(n, dtype=bool)
    f32 = np.float32
    # Agents mutually safe and goals mutually apart (both agents can sit on their goals).
    for pts in (agents[..., :2], goals):
        assert np.all(pair_dist_sq(pts, pts)[:, off] >= f32(world.agent_clearance) ** 2)
    # Agents and goals clear of every obstacle; obstacles do not overlap each other.
    for pts in (agents[..., :2], goals):
        assert np.all(pair_dist_sq(pts, obstacles) >= f32(world.obstacle_clearance) ** 2)
    off_m = ~np.eye(m, dtype=bool)
    assert np.all(
        pair_dist_sq(obstacles, obstacles)[:, off_m] >= f32(2 * world.obstacle_radius) ** 2
    )


@pytest.mark.slow
@settings(max_examples=6, deadline=None)
@given(
    n_agents=st.integers(1, 12),
    n_obstacles=st.integers(0, 8),
    slack=st.floats(1.0005, 2.0),
    seed=st.integers(0, 2**31 - 1),
)
def test_reset_never_unsafe(n_agents: int, n_obstacles: int, slack: float, seed: int) -> None:
    world = CarWorld(
        n_agents=n_agents,
        n_obstacles=n_obstacles,
        arena_half_width=min_half_width(n_agents, n_obstacles) * slack,
    )
    states = batch_reset(world)(jax.random.split(jax.random.key(seed), 32))
    check_reset_batch(world, states, own_check=False)  # numpy only: one compile per example


@pytest.mark.slow
def test_reset_at_scale_64_agents_16_obstacles() -> None:
    world = CarWorld(n_agents=64, n_obstacles=16, arena_half_width=min_half_width(64, 16))
    states = batch_reset(world)(jax.random.split(jax.random.key(3), 16))
    check_reset_batch(world, states)


@pytest.mark.slow
def test_reset_default_world_many_keys() -> None:
    world = CarWorld()
    states = batch_reset(world)(jax.random.split(jax.random.key(1), 2048))
    check_reset_batch(world, states)
    # Uniform placement: positions spread over the whole arena, headings over the circle.
    p = np.asarray(states.agents[..., :2]).reshape(-1, 2)
    assert np.all(p.min(axis=0) < -0.8) and np.all(p.max(axis=0) > 0.8)
    assert abs(float(np.mean(p))) < 0.02
    th = np.asarray(states.agents[..., 3])
    assert th.min() < -3.1 and th.max() > 3.1


def test_reset_deterministic_per_key_and_vmap_matches_single() -> None:
    world = CarWorld(n_agents=4, n_obstacles=4)
    keys = jax.random.split(jax.random.key(7), 8)
    batch = batch_reset(world)(keys)
    assert trees_equal(batch, batch_reset(world)(keys))
    single = jax.jit(world.reset)
    for i in (0, 5):
        assert trees_equal(single(keys[i]), jax.tree.map(lambda a, i=i: a[i], batch))
    assert not np.array_equal(batch.agents[0], batch.agents[1])


def test_reset_accepts_legacy_uint32_keys() -> None:
    world = CarWorld()
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    check_reset_batch(world, batch_reset(world)(keys), own_check=False)


# ----------------------------------------------------------------------------- dynamics


def test_rollout_bit_for_bit_deterministic() -> None:
    world = CarWorld(n_agents=4, n_obstacles=2)
    run_batch = jax.jit(jax.vmap(lambda k: rollout(world, k, 100)))
    keys = jnp.stack([jax.random.key(11), jax.random.key(12)])
    batched = run_batch(keys)
    assert trees_equal(batched, run_batch(keys))
    assert not np.array_equal(batched.agents[0], batched.agents[1])


@pytest.mark.parametrize(
    "world",
    [
        CarWorld(n_agents=4, n_obstacles=2),
        CarWorld(
            n_agents=2,
            n_obstacles=0,
            dt=0.1,
            wheelbase=0.3,
            max_accel=2.5,
            max_steer=0.5,
            max_speed=1.0,
        ),
        CarWorld(n_agents=3, n_obstacles=1, max_steer=1.2),
    ],
    ids=["default", "other-constants", "wide-steering"],
)
def test_step_matches_literal_transcription(world: CarWorld) -> None:
    count = 256
    states = random_states(world, 5, count)
    actions = random_actions(world, 6, (count, world.n_agents))
    # The clip edges exactly; speeds at 0 and max_speed (see random_states) then clip too.
    actions[:8, :, 0], actions[8:16, :, 0] = world.max_accel, -world.max_accel
    actions[16:24, :, 1], actions[24:32, :, 1] = world.max_steer, -world.max_steer
    nxt = jax.jit(jax.vmap(world.step))(states, actions)
    agents, acts = np.asarray(states.agents, np.float64), np.asarray(actions, np.float64)
    want = np.stack([literal_step(world, agents[b], acts[b]) for b in range(count)])
    got = np.asarray(nxt.agents, np.float64)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    # Clipped speeds are exact, and a car at rest never moves or turns in one step.
    v_raw = agents[..., 2] + np.clip(acts[..., 0], -world.max_accel, world.max_accel) * world.dt
    assert np.all(got[..., 2][v_raw <= 0] == 0)
    assert np.all(got[..., 2][v_raw >= world.max_speed] == np.float32(world.max_speed))
    rest = agents[..., 2] == 0
    assert rest.any()
    np.testing.assert_array_equal(got[rest][:, [0, 1, 3]], agents[rest][:, [0, 1, 3]])
    assert np.all(nxt.t == states.t + 1) and not np.any(nxt.invalid_action)
    np.testing.assert_array_equal(nxt.goals, states.goals)
    np.testing.assert_array_equal(nxt.obstacles, states.obstacles)


def test_fast_tan_is_float32_accurate() -> None:
    # The step's polynomial tan (max_steer <= pi/4) against float64 tan on a dense grid,
    # edges included: within 2 ulp everywhere (NumPy's float32 tan is within 1.5 ulp).
    from mamps.cars import _tan_quarter_pi

    x = np.linspace(-math.pi / 4, math.pi / 4, 200_001).astype(np.float32)
    want = np.tan(x.astype(np.float64))
    got = np.asarray(jax.jit(_tan_quarter_pi)(jnp.asarray(x)), np.float64)
    ulp = np.spacing(np.abs(want).astype(np.float32)).astype(np.float64)
    assert np.max(np.abs(got - want) / ulp) <= 2.0
    assert np.all(np.sign(got) == np.sign(x)) and float(_tan_quarter_pi(jnp.float32(0))) == 0.0


def test_fast_sincos_is_float32_accurate() -> None:
    # The step's polynomial sin and cos against float64 on their whole range: random points,
    # a dense grid near 0 and the float32 neighbours of multiples of pi/2 (the reduction's
    # hardest inputs). Absolute error within 8e-8 (NumPy's float32 sin and cos: about 7e-8).
    from mamps.cars import SINCOS_LIMIT, _sincos_poly

    rng = np.random.default_rng(0)
    near = (np.arange(-5215, 5216) * (math.pi / 2)).astype(np.float32)
    x = np.concatenate(
        [
            rng.uniform(-SINCOS_LIMIT, SINCOS_LIMIT, 2_000_000),
            np.linspace(-10.0, 10.0, 400_001),
            [SINCOS_LIMIT, -SINCOS_LIMIT, 0.0, -0.0],
        ]
    ).astype(np.float32)
    x = np.concatenate([x, near, np.nextafter(near, np.inf), np.nextafter(near, -np.inf)])
    assert np.max(np.abs(x)) <= SINCOS_LIMIT
    s, c = (np.asarray(a, np.float64) for a in jax.jit(_sincos_poly)(jnp.asarray(x)))
    assert np.max(np.abs(s - np.sin(x.astype(np.float64)))) <= 8e-8
    assert np.max(np.abs(c - np.cos(x.astype(np.float64)))) <= 8e-8


@pytest.mark.slow
def test_step_values_do_not_depend_on_batching() -> None:
    # The step branches on whole batches (polynomial sin/cos only when every heading is
    # within SINCOS_LIMIT); its values must not: unbatched, small and large vmaps, nested
    # vmaps and batches mixing in- and out-of-range headings agree bit for bit, and stay
    # with the literal equations out of range too.
    from mamps.cars import COND_MIN_AGENTS, SINCOS_LIMIT

    world = CarWorld(n_agents=4, n_obstacles=2)
    count = 2 * COND_MIN_AGENTS
    states = random_states(world, 21, count)
    far = np.float32(SINCOS_LIMIT)
    headings = np.array([far, -far, np.nextafter(far, np.inf), 1e4, -3e5, 1e7, 2.5e9, -1e30])
    mixed = states.agents.at[1::2, :, 3].set(
        jnp.asarray(np.resize(headings, (count // 2, world.n_agents)), jnp.float32)
    )
    actions = jnp.asarray(random_actions(world, 22, (count, world.n_agents)))
    single = jax.jit(world.step)
    for agents in (states.agents, mixed):
        batch = with_agents(states, agents)
        one_by_one = np.stack([single(index(batch, b), actions[b]).agents for b in range(count)])
        large = jax.jit(jax.vmap(world.step))(batch, actions).agents
        small = jax.jit(jax.vmap(world.step))(index(batch, slice(0, 2)), actions[:2]).agents
        nested = jax.jit(jax.vmap(jax.vmap(world.step)))(
            jax.tree.map(lambda a: a.reshape(8, count // 8, *a.shape[1:]), batch),
            actions.reshape(8, count // 8, *actions.shape[1:]),
        ).agents.reshape(large.shape)
        np.testing.assert_array_equal(large, one_by_one)
        np.testing.assert_array_equal(small, one_by_one[:2])
        np.testing.assert_array_equal(nested, one_by_one)
    # one state, many actions (the state unbatched inside the vmap)
    for row in (0, 1):  # headings in range, and out of range
        first = index(with_agents(states, mixed), row)
        shared = jax.jit(jax.vmap(world.step, in_axes=(None, 0)))(first, actions).agents
        want_shared = np.stack([single(first, actions[b]).agents for b in range(count)])
        np.testing.assert_array_equal(shared, want_shared)
    got = np.asarray(large, np.float64)
    ag, ac = np.asarray(mixed, np.float64), np.asarray(actions, np.float64)
    want = np.stack([literal_step(world, ag[b], ac[b]) for b in range(count)])
    np.testing.assert_allclose(got[..., :3], want[..., :3], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(got[..., 3], want[..., 3], rtol=1e-6, atol=1e-5)


@pytest.mark.slow
def test_step_gradients_are_those_of_the_equations() -> None:
    # Autodiff through the dispatched step (unbatched and vmapped) gives the gradient of the
    # plain formula with jnp.sin and jnp.cos.
    world = CarWorld(n_agents=3, n_obstacles=1)
    states = random_states(world, 31, 96)
    actions = jnp.asarray(random_actions(world, 32, (96, world.n_agents))) * 0.4

    def loss(agents: jax.Array, acts: jax.Array, plain: bool) -> jax.Array:
        accel = jnp.clip(acts[..., 0], -world.max_accel, world.max_accel)
        steer = jnp.clip(acts[..., 1], -world.max_steer, world.max_steer)
        x, y, v, th = (agents[..., i] for i in range(4))
        if plain:
            nxt = jnp.stack(
                [
                    x + v * jnp.cos(th) * world.dt,
                    y + v * jnp.sin(th) * world.dt,
                    jnp.clip(v + accel * world.dt, 0.0, world.max_speed),
                    th + v / world.wheelbase * jnp.tan(steer) * world.dt,
                ],
                axis=-1,
            )
        else:
            nxt = world.step(with_agents(index(states, 0), agents), acts).agents
        return jnp.sum(nxt * jnp.array([1.0, -2.0, 3.0, 0.5]))

    grad = jax.grad(loss, argnums=(0, 1))
    got = jax.jit(jax.vmap(lambda a, u: grad(a, u, False)))(states.agents, actions)
    want = jax.jit(jax.vmap(lambda a, u: grad(a, u, True)))(states.agents, actions)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w, rtol=1e-5, atol=1e-6)
    g0 = grad(states.agents[0], actions[0], False)
    np.testing.assert_allclose(g0[0], want[0][0], rtol=1e-5, atol=1e-6)
    assert np.all(np.isfinite(got[0])) and np.any(got[1] != 0)


def test_one_step_by_hand() -> None:
    world = CarWorld(n_agents=2, n_obstacles=0)
    state = world.make_state(
        np.array([[0.0, 0.0, 1.0, 0.0], [0.5, 0.5, 2.0, np.pi / 2]]),
        np.zeros((2, 2)),
        np.zeros((0, 2)),
    )
    nxt = world.step(state, jnp.array([[0.5, 0.0], [-4.0, np.pi / 4]]))
    # Agent 0: straight ahead, x += 1 * 0.025, v += 0.5 * 0.025.
    # Agent 1: heading up, y += 2 * 0.025; brake clipped to -1; theta += 2 / 0.1 * 1 * 0.025.
    want = [[0.025, 0.0, 1.0125, 0.0], [0.5, 0.55, 1.975, np.pi / 2 + 0.5]]
    np.testing.assert_allclose(nxt.agents, want, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("column", [0, 1])
def test_non_finite_action_becomes_the_brake(bad: float, column: int) -> None:
    # Full braking, straight, whatever the shield's backup (the paper's brake or the swerve).
    world = CarWorld(n_agents=4, n_obstacles=1)
    state = jax.tree.map(lambda a: a[0], random_states(world, 9, 1))
    actions = random_actions(world, 10, (4,))
    broken = actions.copy()
    broken[1, column] = bad
    broken[3] = np.nan
    for step in (world.step, jax.jit(world.step)):
        nxt = step(state, jnp.asarray(broken))
        expected = actions.copy()
        expected[[1, 3]] = [-world.max_accel, 0.0]
        assert trees_equal(nxt.agents, step(state, jnp.asarray(expected)).agents)
        np.testing.assert_array_equal(nxt.invalid_action, [False, True, False, True])
        assert np.all(np.isfinite(nxt.agents))
    # The flag describes the last step only.
    assert not np.any(world.step(nxt, jnp.asarray(actions)).invalid_action)


@pytest.mark.parametrize("backup", BACKUP_POLICIES)
def test_backup_keeps_a_stopped_car_still_and_stops_a_moving_one(backup: str) -> None:
    world = CarWorld(backup_policy=backup)
    state = jax.tree.map(lambda a: a[0], random_states(world, 2, 1))
    states = jax.lax.scan(
        lambda s, _: (world.step(s, world.backup(s)), s.agents),
        state,
        None,
        length=world.recovery_horizon,
    )[1]
    assert np.all(states[-1, :, 2] == 0)  # everyone at rest within recovery_horizon states
    if backup == "brake":  # the paper's: the car at max_speed needs all 121, no fewer
        assert world.recovery_horizon == 121 and states[-2, -1, 2] > 0
    # A car at rest stays where it is, heading unchanged.
    np.testing.assert_array_equal(states[:, 0], np.broadcast_to(states[0, 0], states[:, 0].shape))


def test_recovery_horizon_counts_the_slowest_backup_profile() -> None:
    # brake: 120 float32 steps from 3.0, plus x_0. The swerve's slowest profile brakes fully
    # to swerve_slow_speed (80 steps) and then at a quarter of max_accel (160), plus x_0,
    # plus one state for a fused multiply-add that rounds the gentle decrement down.
    assert CarWorld().recovery_horizon == 242
    assert CarWorld(backup_policy="brake").recovery_horizon == 121
    assert CarWorld(swerve_decel_fraction=1.0).recovery_horizon == 121
    assert CarWorld(backup_policy="brake", swerve_decel_fraction=0.1).recovery_horizon == 121


def test_the_slowest_swerve_profile_stops_within_the_horizon() -> None:
    # Always steering (as if something stayed ahead), through the world's own jitted step:
    # the car at max_speed is at rest at state 240, which the horizon covers with one to spare.
    world = CarWorld(n_agents=1, n_obstacles=0)
    state = world.make_state(
        np.array([[0.0, 0.0, world.max_speed, 0.0]]), np.zeros((1, 2)), np.zeros((0, 2))
    )
    gentle = np.float32(world.max_accel * world.swerve_decel_fraction)

    def body(s: CarState, _: None) -> tuple[CarState, jax.Array]:
        slow = s.speeds <= np.float32(world.swerve_slow_speed)
        accel = jnp.where(slow, -gentle, -np.float32(world.max_accel))
        return world.step(s, jnp.stack([accel, jnp.full(1, world.max_steer)], -1)), s.speeds[0]

    speeds = np.asarray(
        jax.jit(lambda s: jax.lax.scan(body, s, None, world.recovery_horizon))(state)[1]
    )
    assert speeds[world.recovery_horizon - 2] == 0 and speeds[world.recovery_horizon - 3] > 0
    assert np.sum((speeds > 0) & (speeds <= world.swerve_slow_speed)) == 160
    np.testing.assert_array_equal(speeds[world.recovery_horizon - 2 :], 0)


def test_swerve_stops_a_car_at_max_speed_heading_at_a_far_obstacle() -> None:
    world = CarWorld(n_agents=1, n_obstacles=1)
    state = world.make_state(
        np.array([[-0.9, 0.0, world.max_speed, 0.0]]), np.zeros((1, 2)), np.array([[0.9, 0.0]])
    )
    assert world.backup(state)[0, 1] == np.float32(world.max_steer)  # dead ahead: left

    def body(s: CarState, _: None) -> tuple[CarState, tuple[jax.Array, jax.Array]]:
        action = world.backup(s)
        return world.step(s, action), (s.agents[0], action[0])

    run = jax.jit(lambda s: jax.lax.scan(body, s, None, length=world.recovery_horizon)[1])
    agents, actions = (np.asarray(a) for a in run(state))
    assert agents[-1, 2] == 0 and np.all(agents[-1] == agents[-2])
    gap = np.linalg.norm(agents[:, :2] - np.float32([0.9, 0.0]), axis=-1)
    assert np.all(gap > world.obstacle_clearance)
    # it turned away at speed and then braked fully, straight, with nothing ahead
    assert np.all(actions[agents[:, 2] > world.swerve_slow_speed, 0] == -world.max_accel)


def one_car(heading: float, obstacle: tuple[float, float], speed: float = 1.0) -> CarState:
    """A swerve world's state: one car at the origin with `heading`, one obstacle."""
    world = CarWorld(n_agents=1, n_obstacles=1)
    return world.make_state(
        np.array([[0.0, 0.0, speed, heading]]), np.zeros((1, 2)), np.array([obstacle])
    )


@pytest.mark.parametrize(
    ("heading", "obstacle", "side"),
    [
        (0.0, (0.5, 0.2), -1),  # ahead-left: steer right
        (0.0, (0.5, -0.2), +1),  # ahead-right: steer left
        (0.0, (0.5, 0.0), +1),  # dead ahead: left
        (0.0, (0.05, 0.9), -1),  # barely ahead, far to the left: still counts
        (math.pi / 2, (-0.2, 0.5), -1),  # heading +y: -x is its left
        (math.pi / 2, (0.2, 0.5), +1),
        (-3 * math.pi / 4, (-0.5, -0.2), +1),  # heading down-left: (-0.5, -0.2) is to its right
        (-3 * math.pi / 4, (-0.2, -0.5), -1),
        (12 * math.pi, (0.5, 0.2), -1),  # headings are not wrapped; six turns are none
    ],
)
def test_swerve_steers_fully_away_from_the_object_ahead(
    heading: float, obstacle: tuple[float, float], side: int
) -> None:
    world = CarWorld(n_agents=1, n_obstacles=1)
    assert world.backup_policy == "auto" and world.backup_name == "swerve"  # the default
    for speed, accel in ((2.0, -1.0), (1.0, -0.25)):  # full above swerve_slow_speed, gentle at it
        action = np.asarray(world.backup(one_car(heading, obstacle, speed)))
        np.testing.assert_array_equal(action, np.float32([[accel, side * world.max_steer]]))


@pytest.mark.parametrize(
    ("speed", "gentle"),
    [
        (3.0, False),
        (float(np.nextafter(np.float32(1.0), np.float32(2.0))), False),  # one ulp above
        (1.0, True),  # exactly swerve_slow_speed: gentle
        (0.3, True),
        (0.0, True),  # at rest: gentle, but nothing moves (see the test below)
    ],
)
def test_swerve_brakes_gently_while_it_steers_at_or_below_the_slow_speed(
    speed: float, gentle: bool
) -> None:
    world = CarWorld(n_agents=1, n_obstacles=1)
    assert (world.swerve_slow_speed, world.swerve_decel_fraction) == (1.0, 0.25)
    accel = -np.float32(world.max_accel * world.swerve_decel_fraction) if gentle else -1.0
    ahead = world.backup(one_car(0.0, (0.5, 0.2), speed))
    np.testing.assert_array_equal(ahead, np.float32([[accel, -world.max_steer]]))
    behind = world.backup(one_car(0.0, (-0.5, 0.2), speed))  # nothing ahead: straight, full
    np.testing.assert_array_equal(behind, np.float32([[-world.max_accel, 0.0]]))
    # a fraction of 1 is the swerve of full braking; other values scale the gentle braking
    for fraction in (1.0, 0.5):
        other = CarWorld(n_agents=1, n_obstacles=1, swerve_decel_fraction=fraction)
        got = other.backup(one_car(0.0, (0.5, -0.2), speed))
        want = -np.float32(fraction) if gentle else -1.0
        np.testing.assert_array_equal(got, np.float32([[want, world.max_steer]]))
    slower = CarWorld(n_agents=1, n_obstacles=1, swerve_slow_speed=0.5)
    want = accel if speed <= 0.5 else -1.0
    np.testing.assert_array_equal(slower.backup(one_car(0.0, (0.5, 0.2), speed))[0, 0], want)


@pytest.mark.parametrize(
    ("heading", "obstacle"),
    [(0.0, (-0.5, 0.1)), (0.0, (-0.01, -0.3)), (0.0, (0.0, 0.4)), (math.pi / 2, (0.3, -0.01))],
    ids=["behind", "behind-right", "abeam", "turned-away"],
)
def test_swerve_goes_straight_when_nothing_is_ahead(
    heading: float, obstacle: tuple[float, float]
) -> None:
    world = CarWorld(n_agents=1, n_obstacles=1)
    np.testing.assert_array_equal(
        world.backup(one_car(heading, obstacle)), np.float32([[-world.max_accel, 0.0]])
    )
    alone = CarWorld(n_agents=1, n_obstacles=0)
    state = alone.make_state(np.array([[0.0, 0.0, 2.0, 0.3]]), np.zeros((1, 2)), np.zeros((0, 2)))
    np.testing.assert_array_equal(alone.backup(state), np.float32([[-alone.max_accel, 0.0]]))


def test_swerve_turns_from_the_nearest_robot_or_obstacle_ahead() -> None:
    world = CarWorld(n_agents=3, n_obstacles=2)
    state = world.make_state(
        np.array(
            [
                [0.0, 0.0, 1.0, 0.0],  # car 0 at the origin heading +x
                [0.4, -0.1, 0.5, math.pi / 2],  # car 1 ahead-right of car 0, heading +y
                [-0.6, -0.6, 0.0, math.pi],  # car 2 behind everyone else, heading -x
            ]
        ),
        np.zeros((3, 2)),
        np.array([[0.6, 0.1], [-0.25, 0.05]]),
    )
    # Car 0: ahead are car 1 (0.41 away, right) and obstacle 0 (0.61, left); obstacle 1 is
    # nearer (0.25) but behind. Car 1 (its left is -x): ahead are obstacle 0 (0.28, right)
    # and car 0 (0.41, left). Car 2 (its left is -y): ahead is nothing (all have x > -0.6).
    # Cars 0 and 1 steer at speeds <= swerve_slow_speed: gentle braking; car 2 brakes fully.
    m = world.max_steer
    want = np.float32([[-0.25, m], [-0.25, m], [-1.0, 0.0]])
    np.testing.assert_array_equal(world.backup(state), want)
    # With obstacle 0 moved up to (0.4, 0.9), car 1's nearest object ahead is car 0, on its
    # left: it turns right. Car 0 still turns from car 1.
    moved = eqx.tree_at(lambda s: s.obstacles, state, state.obstacles.at[0].set([0.4, 0.9]))
    np.testing.assert_array_equal(world.backup(moved)[:, 1], np.float32([m, -m, 0.0]))


@pytest.mark.parametrize("backup", BACKUP_POLICIES)
def test_backup_brakes_by_its_rule_and_steers_by_the_policy(backup: str) -> None:
    world = CarWorld(n_agents=5, n_obstacles=4, backup_policy=backup)
    states = random_states(world, 21, 512)
    actions = np.asarray(jax.jit(jax.vmap(world.backup))(states))
    assert actions.shape == (512, 5, 2) and actions.dtype == np.float32
    accel, steer = actions[..., 0], actions[..., 1]
    if backup == "brake":  # the paper's: exactly [-max_accel, 0] for every car
        assert np.all(accel == -world.max_accel) and not steer.any()
        return
    if backup == "planned":  # the plan in the memory, whatever it holds
        np.testing.assert_array_equal(steer, np.asarray(states.steer))
    else:
        np.testing.assert_array_equal(np.abs(steer[steer != 0]), np.float32(world.max_steer))
        assert 0.8 < np.mean(steer != 0) < 1 and 0.3 < np.mean(steer > 0) < 0.7
    # full braking, except while steering at or below swerve_slow_speed: a quarter of it
    gentle = (steer != 0) & (np.asarray(states.speeds) <= np.float32(world.swerve_slow_speed))
    np.testing.assert_array_equal(accel, np.where(gentle, np.float32(-0.25), np.float32(-1.0)))
    assert 0.2 < np.mean(gentle) < 0.5


@pytest.mark.slow
def test_the_committed_backup_holds_a_full_lock_steering_and_else_swerves() -> None:
    """A committed world's backup: a car whose memory holds a full lock (either way) steers
    so again, any other steers as the swerve; it brakes by the swerve's rule; `step`
    remembers the steering where the action executed was the backup's, else 0; under the backup
    a car's steering, once at full lock, never changes until it stops; a state without the
    memory is refused with a message that says what to do."""
    world = CarWorld(n_agents=5, n_obstacles=4, backup_policy="committed")
    swerve = dataclasses.replace(world, backup_policy="swerve")
    states = random_states(world, 22, 512)
    memory = np.asarray(states.steer)
    lock = np.float32(world.max_steer)
    held = np.abs(memory) == lock
    assert 0.4 < held.mean() < 0.6
    got = np.asarray(jax.jit(jax.vmap(world.backup))(states))
    want = np.asarray(jax.jit(jax.vmap(swerve.backup))(dataclasses.replace(states, steer=None)))
    np.testing.assert_array_equal(got[..., 1], np.where(held, memory, want[..., 1]))
    gentle = (got[..., 1] != 0) & (np.asarray(states.speeds) <= np.float32(world.swerve_slow_speed))
    np.testing.assert_array_equal(
        got[..., 0], np.where(gentle, np.float32(-0.25), np.float32(-1.0))
    )
    assert ((got[..., 1] != want[..., 1]) & held).any()  # it does hold against the swerve
    # step remembers the steering where a car executed the backup's action (clipped), else 0:
    # a policy's own full lock (car 0), a NaN action (2) or a near miss (4) do not commit
    one = index(states, 0)
    backup = np.asarray(world.backup(one))
    np.testing.assert_array_equal(backup[:, 1], np.float32([-lock, -lock, lock, lock, -lock]))
    assert backup[1, 0] == -1.0
    actions = jnp.asarray(
        [[0.5, -2.0], [-1.0, -9.0], [np.nan, 0.2], backup[3], [-1.0, -lock * np.float32(0.999)]]
    )
    np.testing.assert_array_equal(
        world.step(one, actions).steer, np.float32([0.0, -lock, 0.0, lock, 0.0])
    )
    # along a backup rollout, a full-lock steering is held to the end
    moving = eqx.tree_at(lambda s: s.agents, one, one.agents.at[:, 2].set(world.max_speed))

    def body(s: CarState, _: None) -> tuple[CarState, jax.Array]:
        return world.step(s, world.backup(s)), world.backup(s)[:, 1]

    steers = np.asarray(jax.lax.scan(body, moving, None, length=world.recovery_horizon)[1])
    for car in range(world.n_agents):
        first = np.flatnonzero(np.abs(steers[:, car]) == lock)
        if first.size:
            assert (steers[first[0] :, car] == steers[first[0], car]).all()
    with pytest.raises(ValueError, match="CarState.steer"):
        world.backup(dataclasses.replace(one, steer=None))
    assert world.reset(jax.random.key(0)).steer.tolist() == [0.0] * 5
    assert swerve.reset(jax.random.key(0)).steer is None


def test_swerve_keeps_a_car_at_rest_where_it_is() -> None:
    # At rest with an obstacle ahead-left, the swerve steers fully right (braking gently), yet
    # neither the position nor the heading changes (theta' = theta + v / L tan(steer) dt, v = 0).
    world = CarWorld(n_agents=1, n_obstacles=1)
    state = one_car(0.7, (0.5, 0.6), speed=0.0)
    gentle = -np.float32(world.max_accel * world.swerve_decel_fraction)
    np.testing.assert_array_equal(world.backup(state), [[gentle, -np.float32(world.max_steer)]])
    agents = jax.lax.scan(
        lambda s, _: (world.step(s, world.backup(s)), s.agents), state, None, length=50
    )[1]
    np.testing.assert_array_equal(agents, np.broadcast_to(state.agents, agents.shape))


def test_backup_is_a_function_of_the_state_alone() -> None:
    # The same state gives the same actions: called again, jitted, vmapped, or with the
    # fields that are not the physical state (t, goals, the invalid-action flags) changed.
    world = CarWorld(n_agents=4, n_obstacles=3)
    states = random_states(world, 8, 16)
    batched = np.asarray(jax.jit(jax.vmap(world.backup))(states))
    assert np.any(batched[..., 1] != 0)
    for b in (0, 7):
        one = index(states, b)
        other = CarState(
            agents=one.agents,
            goals=-one.goals,
            obstacles=one.obstacles,
            t=jnp.asarray(123, jnp.int32),
            invalid_action=~one.invalid_action,
        )
        for got in (world.backup(one), jax.jit(world.backup)(one), world.backup(other)):
            np.testing.assert_array_equal(got, batched[b])
    brake = CarWorld(n_agents=4, n_obstacles=3, backup_policy="brake")
    want = np.broadcast_to(np.float32([-brake.max_accel, 0.0]), (4, 2))
    np.testing.assert_array_equal(brake.backup(index(states, 0)), want)


# ----------------------------------------------------------------------------- safety


@pytest.mark.slow
def test_closest_approach_test_matches_dense_subsampling() -> None:
    rng = np.random.default_rng(0)
    rel0 = rng.normal(size=(4000, 2)) * rng.choice([0.01, 0.3, 3.0], size=(4000, 1))
    rel1 = rel0 + rng.normal(size=(4000, 2)) * rng.choice([0.0, 0.01, 0.3, 3.0], size=(4000, 1))
    rel1[:400] = rel0[:400]  # no relative motion
    rel1[400:800] = -rel0[400:800]  # straight through each other
    s = np.linspace(0.0, 1.0, 4001)
    pts = rel0[:, None] + s[None, :, None] * (rel1 - rel0)[:, None]
    dense = np.min(np.sum(pts**2, axis=-1), axis=1)  # an upper bound of the true minimum
    seg_sq = np.sum((rel1 - rel0) ** 2, axis=-1)
    lower = dense - seg_sq * (s[1] - s[0]) ** 2  # and a lower bound
    clear_sq = dense * rng.uniform(0.5, 1.5, 4000)  # thresholds around each minimum
    r0, r1 = jnp.asarray(rel0, jnp.float32), jnp.asarray(rel1, jnp.float32)
    got = np.asarray(
        _segment_within(r0[:, 0], r0[:, 1], r1[:, 0], r1[:, 1], jnp.asarray(clear_sq, jnp.float32))
    )
    scale = np.maximum(np.sum(rel0**2, axis=-1), np.sum(rel1**2, axis=-1))
    tol = 1e-5 * scale + 1e-9
    assert np.all(got[dense < clear_sq - tol])  # never misses an approach the samples see
    assert not np.any(got[lower > clear_sq + tol])  # and never sees one that is not there
    assert 0.3 < got.mean() < 0.7


def test_swept_sees_a_corner_cut_that_sampled_misses() -> None:
    # An agent at max speed passes an obstacle whose centre is h < clearance from its path,
    # while both sampled endpoints are outside the clearance.
    kwargs = {"n_agents": 1, "n_obstacles": 1}
    swept, sampled = CarWorld(**kwargs), CarWorld(**kwargs, safety="sampled")
    half = swept.max_speed * swept.dt / 2
    h = 0.218
    assert math.hypot(half, h) > swept.obstacle_clearance > h
    state = swept.make_state(
        np.array([[-half, 0.0, swept.max_speed, 0.0]]), np.zeros((1, 2)), np.array([[0.0, h]])
    )
    nxt = swept.step(state, jnp.zeros((1, 2)))
    assert bool(swept.safe(state)[0]) and bool(swept.safe(nxt)[0])
    assert bool(sampled.safe_step(state, nxt)[0])
    assert not bool(swept.safe_step(state, nxt)[0])


def test_swept_sees_agents_tunnel_through_each_other() -> None:
    # Coarse time step: two cars swap sides within one step, never unsafe at a sample.
    kwargs = {"n_agents": 3, "n_obstacles": 0, "dt": 0.2}
    swept, sampled = CarWorld(**kwargs), CarWorld(**kwargs, safety="sampled")
    state = swept.make_state(
        np.array([[-0.3, 0.0, 3.0, 0.0], [0.3, 0.0, 3.0, np.pi], [0.0, 2.0, 0.0, 0.0]]),
        np.zeros((3, 2)),
        np.zeros((0, 2)),
    )
    nxt = swept.step(state, jnp.zeros((3, 2)))
    assert np.all(swept.safe(state)) and np.all(swept.safe(nxt))
    np.testing.assert_array_equal(sampled.safe_step(state, nxt), [True, True, True])
    np.testing.assert_array_equal(swept.safe_step(state, nxt), [False, False, True])


@pytest.mark.slow
@pytest.mark.parametrize("safety", ["swept", pytest.param("sampled", marks=pytest.mark.slow)])
def test_step_checks_equal_safe_step_and_stable(safety: str) -> None:
    # The fused rollout check the shield uses, against the two protocol calls, on transitions
    # that end within a few ulps of the clearance (where a mismatch would show).
    world = CarWorld(n_agents=3, n_obstacles=1, safety=safety)
    count = 4096
    rng = np.random.default_rng(11)
    states = random_states(world, 12, count)
    agents = np.array(states.agents)
    agents[:, :, 2] *= rng.random((count, 3)) < 0.5  # half at rest
    agents[:, :, 2] = np.where(agents[:, :, 2] < 0.05, 0.0, agents[:, :, 2])
    direction = rng.uniform(-np.pi, np.pi, count)
    unit = np.stack([np.cos(direction), np.sin(direction)], -1)
    gap = world.agent_clearance * (1 + rng.integers(-4, 5, count) * 1e-7)
    agents[:, 1, :2] = agents[:, 0, :2] + gap[:, None] * unit  # agent 0 rests, 1 nearby
    obstacles = np.array(states.obstacles)
    reach = world.obstacle_clearance * (1 + rng.integers(-4, 5, count) * 1e-7)
    obstacles[:, 0] = agents[:, 2, :2] + reach[:, None] * unit[:, ::-1]
    states = CarState(
        agents=jnp.asarray(agents, jnp.float32),
        goals=states.goals,
        obstacles=jnp.asarray(obstacles, jnp.float32),
        t=states.t,
        invalid_action=states.invalid_action,
    )
    actions = world.backup(world.reset(jax.random.key(0)))
    nxt = jax.jit(jax.vmap(world.step, in_axes=(0, None)))(states, actions)
    ok, ok_stable = jax.jit(jax.vmap(world.step_checks))(states, nxt)
    want_ok = jax.jit(jax.vmap(world.safe_step))(states, nxt)
    want_stable = want_ok & jax.jit(jax.vmap(world.stable))(nxt)
    np.testing.assert_array_equal(ok, want_ok)
    np.testing.assert_array_equal(ok_stable, want_stable)
    assert 0.05 < np.mean(want_ok) < 0.95 and np.any(want_stable) and not np.all(want_stable)


def test_swept_safety_on_random_transitions() -> None:
    world = CarWorld(n_agents=5, n_obstacles=4)
    sampled = CarWorld(n_agents=5, n_obstacles=4, safety="sampled")
    count = 512
    states = random_states(world, 4, count)
    actions = random_actions(world, 3, (count, world.n_agents))
    nxt = jax.jit(jax.vmap(world.step))(states, actions)
    swept_ok = np.asarray(jax.jit(jax.vmap(world.safe_step))(states, nxt))
    safe = jax.jit(jax.vmap(world.safe))
    np.testing.assert_array_equal(jax.jit(jax.vmap(sampled.safe_step))(states, nxt), safe(nxt))
    # Swept-safe implies safe at both samples, bit for bit.
    assert not np.any(swept_ok & ~np.asarray(safe(states)))
    assert not np.any(swept_ok & ~np.asarray(safe(nxt)))
    # Against dense sub-sampling of the straight segments: unsafe iff some sub-sample is
    # unsafe, up to float32 slack at the boundary.
    s = jnp.linspace(0.0, 1.0, 65)
    p0, p1 = states.agents[..., :2], nxt.agents[..., :2]
    between = p0[None] + s[:, None, None, None] * (p1 - p0)[None]  # (S, B, N, 2)
    mid = jax.jit(
        jax.vmap(
            lambda p: safe(
                CarState(
                    agents=jnp.concatenate([p, nxt.agents[..., 2:]], -1),
                    goals=nxt.goals,
                    obstacles=nxt.obstacles,
                    t=nxt.t,
                    invalid_action=nxt.invalid_action,
                )
            )
        )
    )(between)
    dense_ok = np.asarray(jnp.all(mid, axis=0))
    assert not np.any(swept_ok & ~dense_ok)  # dense sampling never finds what swept missed
    assert 0 < swept_ok.mean() < 1
    assert np.mean(swept_ok != dense_ok) < 0.01


def test_stable_reached_truncated_and_observe() -> None:
    world = CarWorld(n_agents=2, n_obstacles=1, episode_steps=3)
    state = world.make_state(
        np.array([[0.0, 0.0, 0.0, 0.0], [0.5, 0.0, 1.0, 0.0]]),
        np.array([[0.1, 0.0], [-0.5, 0.0]]),
        np.array([[0.0, 0.6]]),
    )
    np.testing.assert_array_equal(world.stable(state), [True, False])
    np.testing.assert_array_equal(world.reached(state), [True, False])
    assert not bool(world.truncated(state))
    assert bool(world.truncated(world.make_state(state.agents, state.goals, state.obstacles, t=3)))
    obs = world.observe(state)
    assert obs.shape == (2, world.obs_dim) == (2, 7 + 4 + 2)
    np.testing.assert_allclose(obs[0], [0, 1, 0, 0, 0, 0.1, 0, 0.5, 0, 1, 0, 0, 0.6], atol=1e-7)
    one = CarWorld(n_agents=1, n_obstacles=0)
    assert one.observe(one.reset(jax.random.key(0))).shape == (1, 7)


def test_observation_frames() -> None:
    """Body frame: x ahead, y to the left; world frame: MPE's raw differences."""
    agents = np.array([[0.0, 0.0, 1.0, np.pi / 2], [0.5, 0.0, 0.0, 0.0]])
    goals = np.array([[0.0, 0.3], [0.5, 0.4]])
    obstacles = np.array([[-0.6, 0.0]])
    body = CarWorld(n_agents=2, n_obstacles=1)
    world = CarWorld(n_agents=2, n_obstacles=1, observation_frame="world")
    ob = np.asarray(body.observe(body.make_state(agents, goals, obstacles)))
    ow = np.asarray(world.observe(world.make_state(agents, goals, obstacles)))
    np.testing.assert_allclose(ob[:, :5], ow[:, :5])
    # Agent 0 heads +y: its goal (0, 0.3) is straight ahead, the obstacle (-0.6, 0) is on its
    # left, agent 1 (0.5, 0) on its right, and agent 1's velocity relative to it points back.
    np.testing.assert_allclose(ob[0, 5:7], [0.3, 0.0], atol=1e-6)
    np.testing.assert_allclose(ob[0, 7:9], [0.0, -0.5], atol=1e-6)
    np.testing.assert_allclose(ob[0, 9:11], [-1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(ob[0, 11:13], [0.0, 0.6], atol=1e-6)
    np.testing.assert_allclose(ow[0, 5:7], [0.0, 0.3], atol=1e-6)
    np.testing.assert_allclose(ow[0, 11:13], [-0.6, 0.0], atol=1e-6)
    with pytest.raises(ValueError, match="observation_frame"):
        CarWorld(observation_frame="polar")  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- eager calls


@pytest.mark.slow
def test_eager_calls_run_one_compiled_program_with_the_traced_values() -> None:
    from mamps import cars

    world = CarWorld(n_agents=3, n_obstacles=2, backup_policy="swerve")
    states = random_states(world, seed=5, count=4)
    state = jax.tree.map(lambda a: a[1], states)
    actions = jnp.asarray([[1.0, 0.3], [-0.5, -0.7], [jnp.nan, 0.0]], jnp.float32)
    nxt = world.step(state, actions)
    calls = {
        "step": (state, actions),
        "observe": (state,),
        "safe": (state,),
        "safe_step": (state, nxt),
        "stable": (state,),
        "backup": (state,),
        "reached": (state,),
        "reward": (state, actions, nxt),
        "reset": (jax.random.key(3),),
    }
    cars._eager_program.cache_clear()
    for name, args in calls.items():
        eager = getattr(world, name)(*args)
        traced = jax.jit(lambda *a, name=name: getattr(world, name)(*a))(*args)
        for a, b in zip(jax.tree.leaves(eager), jax.tree.leaves(traced), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=name)
    assert cars._eager_program.cache_info().currsize == len(calls)
    # a second call and an equal world reuse the programs; another world compiles its own
    world.step(state, actions)
    CarWorld(n_agents=3, n_obstacles=2, backup_policy="swerve").step(state, actions)
    assert cars._eager_program.cache_info().currsize == len(calls)
    CarWorld(n_agents=3, n_obstacles=2, backup_policy="brake").step(state, actions)
    assert cars._eager_program.cache_info().currsize == len(calls) + 1
    # inside a trace the method runs as written: no nested program in the jaxpr
    plain = functools.partial(CarWorld.step.__wrapped__, world)  # type: ignore[attr-defined]
    assert str(jax.make_jaxpr(world.step)(state, actions)) == str(
        jax.make_jaxpr(plain)(state, actions)
    )
    # vmap and grad see tracers too
    batched = jax.vmap(world.safe)(states)
    assert batched.shape == (4, 3)
    grad = jax.grad(lambda a: world.step(state, a).agents.sum())(actions.at[2, 0].set(0.5))
    assert np.all(np.isfinite(np.asarray(grad)))


def test_car_state_is_a_record_that_jax_rebuilds_as_given() -> None:
    """CarState is a `mamps.records.record`: C++-flattened, frozen, every field a leaf, the
    slip default only where slip is omitted (never on a rebuild); ShieldInfo (a NamedTuple)
    is a pytree of its four fields."""
    from mamps.shield import ShieldInfo

    world = CarWorld(n_agents=3, n_obstacles=2, backup_policy="committed")
    state = world.reset(jax.random.key(1))
    leaves, treedef = jax.tree.flatten(state)
    assert len(leaves) == 7 and "CarState" in str(treedef)
    assert jax.tree.unflatten(treedef, leaves).steer is state.steer
    # rebuilt with placeholders (what eqx.partition and eqx.tree_at do): kept as given
    dynamic, static = eqx.partition(state, eqx.is_array)
    assert static.slip is None and static.agents is None and static.steer is None
    back = eqx.combine(dynamic, static)
    for a, b in zip(jax.tree.leaves(back), leaves, strict=True):
        assert a is b
    moved = eqx.tree_at(lambda s: s.agents, state, state.agents + 1)
    np.testing.assert_array_equal(moved.slip, state.slip)
    assert dataclasses.replace(state, t=jnp.int32(5)).t == 5
    with pytest.raises(dataclasses.FrozenInstanceError):
        state.t = jnp.int32(1)  # type: ignore[misc]
    # omitted slip: zeros of the batch shape; a memoryless state has no steer leaf
    batch = CarState(
        jnp.zeros((2, 3, 4)), jnp.zeros((2, 3, 2)), jnp.zeros((2, 2, 2)), jnp.zeros(2, jnp.int32),
        jnp.zeros((2, 3), bool),
    )  # fmt: skip
    assert batch.slip.shape == (2, 3) and batch.steer is None and len(jax.tree.leaves(batch)) == 6
    info = ShieldInfo(
        use_learned=jnp.ones(3, bool), recoverable=jnp.ones(3, bool),
        certified=jnp.asarray(True), iterations=jnp.int32(1),
    )  # fmt: skip
    assert len(jax.tree.leaves(info)) == 4 and "ShieldInfo" in str(jax.tree.structure(info))


def test_eager_calls_keep_the_input_errors() -> None:
    world = CarWorld(n_agents=2, n_obstacles=1)
    state = world.reset(jax.random.key(0))
    with pytest.raises(ValueError, match=r"actions has shape \(3, 2\); this world needs \(2, 2\)"):
        world.step(state, jnp.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"disturbance has shape"):
        CarWorld(n_agents=2, n_obstacles=1, disturbance=0.1).step(
            state, jnp.zeros((2, 2)), jnp.zeros((3, 2))
        )


def test_the_auto_backup_is_the_swerve_to_64_cars_and_the_planned_backup_beyond() -> None:
    from mamps.cars.backups import SWERVE_MAX_AGENTS, backup_name

    assert SWERVE_MAX_AGENTS == 64
    assert CarWorld(n_agents=64, n_obstacles=1, arena_half_width=4.0).backup_name == "swerve"
    big = CarWorld(n_agents=65, n_obstacles=1, arena_half_width=4.0)
    assert big.backup_policy == "auto" and big.backup_name == "planned"
    assert big.backup_object.memory and big.reset(jax.random.key(0)).steer is not None
    assert (
        CarWorld(
            n_agents=65, n_obstacles=1, arena_half_width=4.0, backup_policy="brake"
        ).backup_name
        == "brake"
    )
    with pytest.raises(ValueError, match="backup_policy='Swerve' is invalid"):
        backup_name("Swerve", 4)
