"""The planned backup: its memory, its per-car rollouts, and its broad phase's exact decisions."""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mamps import CarState, CarWorld, Shield, ShieldInfo
from mamps.baselines import adversarial_policy, goal_policy, random_policy
from mamps.cars import backups, broad_phase
from mamps.geometry import broad_phase_slack

FIELDS = ("use_learned", "recoverable", "certified", "iterations")
MODES = ("swept", "sampled")


def world(n: int, safety: str = "swept", **kw: object) -> CarWorld:
    """N cars and N obstacles at the paper's 4A4O density, the planned backup's broad phase on."""
    return CarWorld(
        n_agents=n,
        n_obstacles=n,
        arena_half_width=max(1.0, math.sqrt(n) / 2),
        backup_policy="planned",
        broad_phase="on",
        safety=safety,  # type: ignore[arg-type]
        **kw,  # type: ignore[arg-type]
    )


@pytest.mark.slow
def test_the_memory_holds_the_plan_on_the_backup_and_plans_from_the_state_before_the_step() -> None:
    w = CarWorld(n_agents=4, n_obstacles=4, backup_policy="planned")
    start = w.reset(jax.random.key(0))
    assert np.asarray(start.steer).tolist() == [0.0] * 4
    go = jnp.tile(jnp.asarray([1.0, 0.2], jnp.float32), (4, 1))
    moving = w.step(w.step(start, go), go)
    plan = backups.planned_steer(w, moving)
    nxt = w.step(moving, go)  # the learned action: the plan from `moving`, before the step
    np.testing.assert_array_equal(nxt.steer, plan)
    lock = np.float32(w.max_steer)
    assert set(np.abs(np.asarray(plan)).tolist()) <= {0.0, float(lock)}
    # the backup steers the plan and keeps it, whatever is ahead after the step
    held = w.step(nxt, w.backup(nxt))
    np.testing.assert_array_equal(w.backup(nxt)[:, 1], nxt.steer)
    np.testing.assert_array_equal(held.steer, nxt.steer)
    # a car whose memory holds a full lock and that executes something else replans
    mixed = jnp.where(jnp.arange(4)[:, None] == 0, go, w.backup(nxt))
    after = w.step(nxt, mixed)
    np.testing.assert_array_equal(after.steer[1:], nxt.steer[1:])
    assert after.steer[0] == backups.planned_steer(w, nxt)[0]
    with pytest.raises(ValueError, match="steering memory"):
        w.backup(dataclasses.replace(nxt, steer=None))
    # a plan from outside (NaN, beyond the lock) gives finite actions within the limits
    odd = dataclasses.replace(nxt, steer=jnp.asarray([jnp.nan, 3.0, -3.0, 0.1], jnp.float32))
    np.testing.assert_array_equal(w.backup(odd)[:, 1], np.float32([0.0, lock, -lock, 0.1]))


def test_the_plan_reads_only_what_is_ahead_within_its_radius() -> None:
    """One car heading +x; an obstacle ahead to its left within, then beyond, the radius,
    then behind it: right, straight, straight."""
    w = CarWorld(n_agents=1, n_obstacles=1, backup_policy="planned", plan_radius=0.5)
    car = np.array([[0.0, 0.0, 1.0, 0.0]], np.float32)
    steer = []
    for z in ([0.4, 0.1], [0.6, 0.1], [-0.3, 0.1]):
        s = w.make_state(car, [[0.9, 0.9]], [z])
        steer.append(float(backups.planned_steer(w, s)[0]))
    assert steer == [-float(np.float32(w.max_steer)), 0.0, 0.0]
    with pytest.raises(ValueError, match="plan_radius"):
        CarWorld(plan_radius=-1.0)


@jax.jit
def _planned_both_ways(states: CarState) -> tuple[jax.Array, jax.Array, jax.Array]:
    w = world(160)
    r = w.plan_radius

    def one(s: CarState) -> tuple[jax.Array, jax.Array, jax.Array]:
        listed, complete = backups.steer_away_listed(w, s, r)
        return listed, complete, backups.steer_away(w, s, r)

    return jax.vmap(one)(states)


@pytest.mark.slow
def test_the_plans_listed_pairs_give_the_every_pair_plan() -> None:
    """From N + M = PLAN_GRID_MIN_OBJECTS the plan reads a sort-and-sweep's pair list: the same
    plan as the every-pair test on random starts with random headings, and on cars placed a
    float32 ulp inside and outside the radius of their neighbours (along x and along y)."""
    w = world(160)
    starts = jax.vmap(w.reset)(jax.random.split(jax.random.key(5), 24))
    r = np.float32(w.plan_radius)
    edge = np.asarray(starts.agents).copy()
    for k, ulps in enumerate((-1, 0, 1)):  # car 2j + 1 at the radius (+- ulps) from car 2j
        d = r + ulps * np.spacing(r)
        rows = edge[8 * k : 8 * k + 8]
        axis = k % 2
        rows[:, 1::2, axis] = rows[:, 0::2, axis] + d
        rows[:, 1::2, 1 - axis] = rows[:, 0::2, 1 - axis]
        rows[:, 0::2, 3] = 0.0 if axis == 0 else np.pi / 2  # facing the other one
    states = dataclasses.replace(starts, agents=jnp.asarray(edge))
    listed, complete, dense = (np.asarray(a) for a in _planned_both_ways(states))
    assert complete.all()
    np.testing.assert_array_equal(listed, dense)
    assert 0.5 < np.mean(dense != 0) < 1  # both plans: a side, and straight


@pytest.mark.slow
def test_an_overflowing_plan_list_falls_back_to_the_every_pair_plan() -> None:
    """Every car and obstacle inside one radius: the list overflows, and the plan of the
    sort-and-sweep path (`planned_steer` from PLAN_GRID_MIN_OBJECTS) is the every-pair one."""
    w = world(160)
    rng = np.random.default_rng(0)
    s = w.reset(jax.random.key(1))
    crowd = np.asarray(s.agents).copy()
    crowd[:, :2] = rng.uniform(-0.3, 0.3, (160, 2))
    crowded = dataclasses.replace(s, agents=jnp.asarray(crowd), obstacles=s.obstacles * 0.05)
    listed, complete, dense = (
        np.asarray(a[0]) for a in _planned_both_ways(jax.tree.map(lambda x: x[None], crowded))
    )
    assert not complete
    swept = backups.steer_away_swept(w, crowded, w.plan_radius)
    np.testing.assert_array_equal(np.asarray(swept), dense)


@jax.jit
def _tracks(s: CarState, first: jax.Array) -> broad_phase.Tracks:
    w = world(64)
    return broad_phase.trajectories(w, s, first, w.recovery_horizon)


@pytest.mark.slow
def test_a_cars_backup_path_depends_on_its_own_first_action_alone() -> None:
    """`per_car`: changing the other cars' first actions leaves car 0's tracks as they were."""
    w = world(64)
    s = w.reset(jax.random.key(2))
    go = jnp.tile(jnp.asarray([1.0, 0.3], jnp.float32), (64, 1))
    for _ in range(20):
        s = w.step(s, go)
    other = go.at[1:].set(jnp.asarray([-1.0, -0.7], jnp.float32))
    a, b = _tracks(s, go), _tracks(s, other)
    np.testing.assert_array_equal(a.x[:, 0], b.x[:, 0])
    np.testing.assert_array_equal(a.y[:, 0], b.y[:, 0])
    assert not np.array_equal(a.x[1, 1:], b.x[1, 1:])  # the others' did change
    assert float(jnp.ptp(a.x[1, 0])) > 0.05  # car 0 moves, and turns as planned


@functools.cache
def crowded_states(n: int, episodes: int) -> tuple[CarState, jax.Array]:
    """(states, proposals): goal-seeking, random or hostile proposals (1.5x beyond the action
    box, 10% NaN), under MAMPS with the planned backup's broad phase, every 5th step of 60."""
    w = world(n)
    shield = Shield(w)
    goal, rand, adv = goal_policy(w), random_policy(w), adversarial_policy(w)

    def episode(key: jax.Array) -> tuple[CarState, jax.Array]:
        def body(s: CarState, k: jax.Array) -> tuple[CarState, tuple[CarState, jax.Array]]:
            k1, k2, k3, k4 = jax.random.split(k, 4)
            which = jax.random.randint(k3, (n, 1), 0, 3)
            proposed = jnp.where(
                which == 0, goal(s, k1), jnp.where(which == 1, rand(s, k2), adv(s, k1))
            )
            proposed = jnp.where(jax.random.bernoulli(k4, 0.1, (n, 1)), jnp.nan, 1.5 * proposed)
            actions, _ = shield(s, proposed)
            return w.step(s, actions), (s, proposed)

        keys = jax.random.split(key, 61)
        return jax.lax.scan(body, w.reset(keys[0]), keys[1:])[1]

    out = jax.jit(lambda k: jax.lax.map(episode, k))(jax.random.split(jax.random.key(n), episodes))
    return jax.tree.map(lambda x: x[:, 10::5].reshape(-1, *x.shape[2:]), out)


@functools.cache
def comparison(w: CarWorld):
    fast, slow = Shield(w), Shield(dataclasses.replace(w, broad_phase="off"))

    def one(s: CarState, p: jax.Array) -> tuple[ShieldInfo, ShieldInfo, jax.Array, jax.Array]:
        first = jnp.where(jnp.all(jnp.isfinite(p), -1)[:, None], p, w.backup(s))
        done = broad_phase.recovery_check(w, s, first, w.recovery_horizon)[1]
        return fast(s, p)[1], slow(s, p)[1], done, jnp.all(w.safe(s))

    return jax.jit(lambda s, p: jax.lax.map(lambda a: one(*a), (s, p)))


@pytest.mark.slow
@pytest.mark.xdist_group("planned_64")
@pytest.mark.parametrize("safety", MODES)
def test_the_broad_phase_decides_as_the_dense_test(safety: str) -> None:
    """Crowded mid-episode states at N = 64, both safety modes: every decision bit for bit,
    from the broad phase itself (not its fallback); the shielded episodes were never unsafe."""
    states, proposed = crowded_states(64, 3)
    fast, slow, complete, safe = comparison(world(64, safety))(states, proposed)
    for f in FIELDS:
        np.testing.assert_array_equal(getattr(fast, f), getattr(slow, f), err_msg=f)
    assert np.asarray(complete).all() and np.asarray(safe).all()
    learned = np.asarray(fast.use_learned)
    assert 0.05 < 1 - learned.mean() < 0.95  # the shield has work to do
    assert not learned[np.isnan(np.asarray(proposed)).any(-1)].any()


@pytest.mark.slow
@pytest.mark.xdist_group("planned_64")
def test_an_overflowing_pair_list_falls_back_to_the_dense_test() -> None:
    states, proposed = crowded_states(64, 3)
    tiny = world(64, pair_capacity=3)
    fast, slow, complete, _ = comparison(tiny)(states, proposed)
    assert not np.asarray(complete).any()
    for f in FIELDS:
        np.testing.assert_array_equal(getattr(fast, f), getattr(slow, f), err_msg=f)


@pytest.mark.slow
@pytest.mark.xdist_group("planned_64")
def test_theorem_1_with_the_broad_phase_at_64_cars() -> None:
    """From random stable starts, MAMPS with the planned backup's broad phase is never unsafe
    at any instant (swept), under random and hostile proposals: four episodes in one call."""

    @jax.jit
    def safety(keys: jax.Array) -> jax.Array:
        w = world(64)
        shield, rand, adv = Shield(w), random_policy(w), adversarial_policy(w)

        def episode(key: jax.Array) -> jax.Array:
            def body(s: CarState, k: jax.Array) -> tuple[CarState, jax.Array]:
                hostile = jax.random.bernoulli(k, 0.5, (w.n_agents, 1))
                actions, _ = shield(s, jnp.where(hostile, adv(s, k), rand(s, k)))
                nxt = w.step(s, actions)
                return nxt, w.safe_step(s, nxt)

            return jax.lax.scan(body, w.reset(key), jax.random.split(key, 60))[1]

        return jax.lax.map(episode, keys)

    assert np.asarray(safety(jax.random.split(jax.random.key(11), 4))).all()


def test_auto_turns_the_broad_phase_on_for_the_planned_backup_from_64_cars() -> None:
    at = functools.partial(CarWorld, n_obstacles=4, backup_policy="planned")
    assert at(n_agents=64, arena_half_width=4).uses_broad_phase
    assert not at(n_agents=16, arena_half_width=2).uses_broad_phase
    assert not at(n_agents=64, arena_half_width=4, disturbance=0.05).uses_broad_phase


@functools.cache
def pair_comparison(safety: str):
    return comparison(
        CarWorld(
            n_agents=3,
            n_obstacles=1,
            backup_policy="planned",
            broad_phase="on",
            safety=safety,  # type: ignore[arg-type]
        )
    )


@jax.jit
def _stopping(start: CarState) -> broad_phase.Tracks:
    w = CarWorld(n_agents=3, n_obstacles=1, backup_policy="planned", broad_phase="on")
    return broad_phase.trajectories(w, start, w.backup(start), w.recovery_horizon)


@pytest.mark.slow
@pytest.mark.parametrize("safety", MODES)
def test_pairs_at_the_edges_of_the_cut_off(safety: str) -> None:
    """Cars at rest and cars stopping on their plans (either lock, or straight) next to a car
    at rest, where they stop a float32 ulp inside and outside the contact distance and the
    broad phase's cut-off (clearance + slack), apart along x and along y: same decisions."""
    w = CarWorld(n_agents=3, n_obstacles=1, backup_policy="planned", broad_phase="on")
    clear = w.agent_clearance
    slack = float(broad_phase_slack(jnp.float32(3.0)))
    lock = np.float32(w.max_steer)
    states = []
    for gap in (clear, clear + slack):
        for ulps in (-2, 0, 2):
            d = float(np.float32(gap) + ulps * np.spacing(np.float32(gap)))
            for v, head, plan in ((0.0, 0.0, 0.0), (0.5, math.pi, lock), (1.0, 0.5, -lock)):
                for axis in (0, 1):
                    agents = np.array(
                        [[0, 0, 0, 0], [d, 0, v, head], [-1.5, 1.5, 0, 0]], np.float32
                    )
                    if axis:
                        agents[1] = [0, d, v, head + math.pi / 2]
                    memory = jnp.asarray([0.0, plan, 0.0], jnp.float32)
                    if v:  # start car 1 back so that it stops where it would have stood
                        start = dataclasses.replace(
                            w.make_state(agents, np.zeros((3, 2)), [[1.5, -1.5]]), steer=memory
                        )
                        tracks = _stopping(start)
                        agents[1, 0] -= float(tracks.x[0, 1, -1] - tracks.x[0, 1, 0])
                        agents[1, 1] -= float(tracks.y[0, 1, -1] - tracks.y[0, 1, 0])
                    s = w.make_state(agents, np.zeros((3, 2)), [[1.5, -1.5]])
                    states.append(dataclasses.replace(s, steer=memory))
    batch = jax.tree.map(lambda *x: jnp.stack(x), *states)
    proposals = jnp.tile(jnp.asarray([1.0, 0.3], jnp.float32), (len(states), 3, 1))
    fast, slow, complete, _ = pair_comparison(safety)(batch, proposals)
    for f in FIELDS:
        np.testing.assert_array_equal(getattr(fast, f), getattr(slow, f), err_msg=f)
    assert np.asarray(complete).all()
    assert 0 < np.asarray(fast.recoverable).mean() < 1
