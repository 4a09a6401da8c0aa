"""The shield's fast paths decide exactly as the plain rollout.

Two speed-ups of the shield's backup rollouts (docs/benchmarks.md): the swerve's nearest
object by one variadic reduction (`mamps.cars.backups.swerve_steer`, N + M <= 16) and the
early decision `CarWorld.recovers_within`. Each must leave every decision (use_learned,
recoverable, certified, iterations, actions) the same bit for bit. `Plain` below is the car
world without them: the swerve by min-reductions (the formulation `swerve_steer` takes
beyond 16 neighbours) and no early decision.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from crowds import crowded_states, with_agents
from mamps import CarState, CarWorld, Shield, check_system
from mamps.cars import F32, Backup, Brake, Committed, Swerve, _sincos
from mamps.cars.clearances import clearances
from mamps.geometry import pairwise
from mamps.shield import backup_rollout
from mamps.system import step_checks


class PlainSwerve(Swerve):
    """The swerve's steering by min-reductions, whatever the number of neighbours."""

    def steer(self, world: CarWorld, state: CarState) -> jax.Array:
        _, mask = clearances(world)
        p, th = state.positions, state.headings
        qx, qy = pairwise(p, jnp.concatenate([p, state.obstacles]))
        dx, dy = -qx, -qy
        sin, cos = (a[:, None] for a in _sincos(th))
        ahead = cos * dx + sin * dy
        left = -sin * dx + cos * dy
        candidate = mask & (ahead > 0)
        dist_sq = jnp.where(candidate, dx * dx + dy * dy, jnp.inf)
        index = jnp.arange(dist_sq.shape[1], dtype=jnp.int32)[None]
        at_min = dist_sq == jnp.min(dist_sq, axis=1, keepdims=True)
        nearest = jnp.min(jnp.where(at_min, index, dist_sq.shape[1]), axis=1, keepdims=True)
        side = jnp.sum(jnp.where(index == nearest, left, F32(0)), axis=1)
        away = jnp.where(side > 0, -F32(world.max_steer), F32(world.max_steer))
        return jnp.where(jnp.any(candidate, axis=1), away, F32(0))


class PlainCommitted(Committed, PlainSwerve):
    """The committed backup over `PlainSwerve`'s steering."""


PLAIN_BACKUPS = {"brake": Brake(), "swerve": PlainSwerve(), "committed": PlainCommitted()}


class Plain(CarWorld):
    """The car world with the shield's fast paths taken out (same dynamics and safety)."""

    recovers_within = None

    @property
    def backup_object(self) -> Backup:
        return PLAIN_BACKUPS[self.backup_name]


def plain(world: CarWorld) -> Plain:
    return Plain(**{f.name: getattr(world, f.name) for f in dataclasses.fields(world)})


def state_of(world: CarWorld, agents: np.ndarray, obstacles: np.ndarray) -> CarState:
    """A state from arrays as they are (non-finite values allowed, unlike `make_state`)."""
    n = world.n_agents
    return CarState(
        agents=jnp.asarray(agents, F32).reshape(n, 4),
        goals=jnp.zeros((n, 2), F32),
        obstacles=jnp.asarray(obstacles, F32).reshape(-1, 2),
        t=jnp.asarray(0, jnp.int32),
        invalid_action=jnp.zeros(n, bool),
    )


# ----------------------------------------------------------------------------- states


README_EPISODES, ROAM_EPISODES = 2, 8


@functools.cache
def shielded_episodes(world: CarWorld) -> tuple[CarState, jax.Array]:
    """(states, proposed) of every step of MAMPS-shielded episodes: `README_EPISODES` of the
    README's full-throttle policy [1.0, 0.3] (seed 0), then `ROAM_EPISODES` of "roam"
    (seed 1): acceleration uniform in [-0.5, 1], steering N(0, 0.3), proposals 1.5x beyond
    the action box on a tenth of the cars. One program per world (the policy traced)."""
    shield = Shield(world, "mamps")
    n = world.n_agents

    def propose(state: CarState, key: jax.Array, readme: jax.Array) -> jax.Array:
        k1, k2, k3 = jax.random.split(key, 3)
        accel = jax.random.uniform(k1, (n,), minval=-0.5, maxval=1.0)
        act = jnp.stack([accel, 0.3 * jax.random.normal(k2, (n,))], axis=-1)
        wild = jax.random.uniform(k3, (n, 1)) < 0.1
        roam = jnp.where(wild, 1.5 * jnp.sign(act) * jnp.array([1.0, 0.8]), act)
        return jnp.where(readme, jnp.tile(jnp.array([1.0, 0.3], F32), (n, 1)), roam)

    def run(key: jax.Array, readme: jax.Array) -> tuple[CarState, jax.Array]:
        def body(state: CarState, k: jax.Array) -> tuple[CarState, tuple[CarState, jax.Array]]:
            proposed = propose(state, k, readme)
            actions, _ = shield(state, proposed)
            return world.step(state, actions), (state, proposed)

        keys = jax.random.split(key, world.episode_steps + 1)
        _, out = jax.lax.scan(body, world.reset(keys[0]), keys[1:])
        return out

    keys = jnp.concatenate(
        [jax.random.split(jax.random.key(0), README_EPISODES),
         jax.random.split(jax.random.key(1), ROAM_EPISODES)]
    )  # fmt: skip
    readme = jnp.arange(README_EPISODES + ROAM_EPISODES) < README_EPISODES
    return jax.jit(jax.vmap(run))(keys, readme)


def episode_states(world: CarWorld, policy: str, every: int) -> tuple[CarState, jax.Array]:
    """(states, proposed) of `shielded_episodes` under `policy` ("readme" or "roam"), every
    `every` steps from step 10."""
    episodes = slice(0, README_EPISODES) if policy == "readme" else slice(README_EPISODES, None)
    pick = slice(10, world.episode_steps, every)
    return jax.tree.map(
        lambda x: x[episodes, pick].reshape(-1, *x.shape[2:]), shielded_episodes(world)
    )


# ----------------------------------------------------------------------------- decisions


def decisions(world: CarWorld, method: str, states: CarState, proposed: jax.Array) -> dict:
    actions, info = jax.jit(jax.vmap(Shield(world, method)))(states, proposed)
    return {
        "actions": np.asarray(actions),
        "use_learned": np.asarray(info.use_learned),
        "recoverable": np.asarray(info.recoverable),
        "certified": np.asarray(info.certified),
        "iterations": np.asarray(info.iterations),
    }


def assert_same_decisions(world: CarWorld, method: str, states: CarState, proposed: jax.Array):
    fast = decisions(world, method, states, proposed)
    slow = decisions(plain(world), method, states, proposed)
    for key in fast:
        np.testing.assert_array_equal(fast[key], slow[key], err_msg=f"{method}: {key}")
    return fast


DEFAULT_4A4O = pytest.mark.xdist_group("fast_paths_4a4o")
"""The tests that share `shielded_episodes` of the default 4A4O world (one worker runs them)."""
SETTINGS = [
    pytest.param("swept", "swerve", 4, 4, ("mamps", "naive"), marks=DEFAULT_4A4O),
    ("sampled", "brake", 3, 3, ("mamps", "exact")),
    pytest.param("swept", "swerve", 8, 4, ("mamps",), marks=pytest.mark.slow),
]


@pytest.mark.slow
@pytest.mark.parametrize(("safety", "backup", "n", "m", "methods"), SETTINGS)
def test_fast_paths_decide_as_the_plain_rollout_on_mid_episode_states(
    safety: str, backup: str, n: int, m: int, methods: tuple[str, ...]
) -> None:
    half = 1.0 if n <= 4 else 1.4
    world = CarWorld(
        n_agents=n, n_obstacles=m, arena_half_width=half, safety=safety, backup_policy=backup
    )  # type: ignore[arg-type]
    readme = episode_states(world, "readme", every=3)
    roam = episode_states(world, "roam", every=10)
    crowd = crowded_states(world, 300, seed=2)
    states, proposed = jax.tree.map(lambda *x: jnp.concatenate(x), readme, roam, crowd)
    for method in methods:
        out = assert_same_decisions(world, method, states, proposed)
        if method == "mamps":  # the states exercise the shield: it intervenes, and fails
            assert 0.05 < np.mean(~out["use_learned"].all(axis=1)) < 0.95
            assert 0.0 < np.mean(out["certified"]) < 1.0


@pytest.mark.slow
@DEFAULT_4A4O
def test_the_early_decision_ends_rollouts_sooner_on_the_readme_loop() -> None:
    world = CarWorld(n_agents=4, n_obstacles=4)
    states, proposed = episode_states(world, "readme", every=5)

    @jax.jit
    @jax.vmap
    def length(state: CarState, prop: jax.Array) -> jax.Array:
        nxt = world.step(state, prop)
        ok, ok_stable = step_checks(world, state, nxt)
        fast = backup_rollout(world, nxt, ok, ok_stable, world.recovery_horizon)
        full = backup_rollout(world, nxt, ok, ok_stable, world.recovery_horizon, early=False)
        assert_eq = jnp.all(fast.recoverable == full.recoverable)
        return jnp.stack([fast.t, full.t, assert_eq.astype(jnp.int32)])

    fast_t, full_t, equal = np.asarray(length(states, proposed)).T
    assert equal.all()
    assert (fast_t <= full_t + 7).all()  # an early decision lands on a stride of 8 steps
    assert fast_t.mean() < 0.85 * full_t.mean()


# ----------------------------------------------------------------------------- the swerve


@pytest.mark.slow
def test_the_swerve_by_one_reduction_steers_as_the_min_reductions() -> None:
    world = CarWorld(n_agents=4, n_obstacles=4)
    reference = plain(world)
    states, _ = crowded_states(world, 4000, seed=3)
    np.testing.assert_array_equal(
        jax.jit(jax.vmap(world.backup))(states), jax.jit(jax.vmap(reference.backup))(states)
    )
    # ties (two objects at exactly the same distance, one on each side), dead ahead, abeam,
    # and non-finite positions: car 0 at the origin heading +x (sin 0 = 0, cos 0 = 1 exactly)
    car = [0.0, 0.0, 0.5, 0.0]
    far = [[5.0, 5.0, 0.0, 0.0], [-5.0, 5.0, 0.0, 0.0], [5.0, -5.0, 0.0, 0.0]]
    layouts = [
        [[0.5, 0.25], [0.5, -0.25], [3.0, 3.0], [3.0, -3.0]],  # tie: left first
        [[0.5, -0.25], [0.5, 0.25], [3.0, 3.0], [3.0, -3.0]],  # tie: right first
        [[0.5, 0.0], [0.6, 0.0], [3.0, 3.0], [3.0, -3.0]],  # dead ahead
        [[0.0, 0.4], [0.0, -0.4], [-0.3, 0.0], [3.0, -3.0]],  # abeam and behind only
        [[np.nan, 0.3], [0.5, np.nan], [np.inf, 0.0], [3.0, -3.0]],  # non-finite
        [[3e19, 1e19], [3e19, -1e19], [3.0, 3.0], [3.0, -3.0]],  # squared distances overflow
    ]
    for z in layouts:
        state = state_of(world, np.array([car, *far]), np.array(z))
        np.testing.assert_array_equal(world.backup(state), reference.backup(state), err_msg=z)
    assert (
        float(world.backup(state_of(world, np.array([car, *far]), np.array(layouts[0])))[0, 1]) < 0
    )


@pytest.mark.slow
def test_the_swerve_reduction_is_differentiable_through_the_step() -> None:
    world = CarWorld(n_agents=4, n_obstacles=4)
    state = jax.tree.map(lambda x: x[0], crowded_states(world, 1, seed=4)[0])

    def loss(agents: jax.Array) -> jax.Array:
        s = with_agents(state, agents)
        return jnp.sum(world.step(s, world.backup(s)).agents)

    grad = jax.jit(jax.grad(loss))(state.agents)  # one program, not ~140 eager ones
    assert np.isfinite(np.asarray(grad)).all()


def first_of(tree: object, n: int) -> object:
    return jax.tree.map(lambda x: x[:n], tree)


# ----------------------------------------------------------------------------- early decision


@pytest.mark.parametrize(
    ("backup", "fraction"), [("swerve", 0.25), ("swerve", 1.0), ("brake", 1.0)]
)
def test_stopping_bounds_cover_the_slowest_profile_through_step(
    backup: str, fraction: float
) -> None:
    """The reach and step bounds hold for the slowest braking the backup can do, stepped by
    the world's own `step` (float32), from speeds at and around every threshold."""
    world = CarWorld(
        n_agents=1, n_obstacles=0, backup_policy=backup, swerve_decel_fraction=fraction
    )  # type: ignore[arg-type]
    s0, d = world.swerve_slow_speed, world.max_accel * world.dt
    edges = [world.max_speed, s0, s0 + d, s0 - d, 0.5, d, 2 * d, 1e-6, 0.0]
    speeds = np.concatenate([np.linspace(0, world.max_speed, 601), edges]).astype(np.float32)
    speeds = np.concatenate([speeds, np.nextafter(speeds, 10), np.nextafter(speeds, -1)])
    speeds = np.clip(speeds, 0, world.max_speed).astype(np.float32)
    slow = backup == "swerve"

    @jax.jit
    @jax.vmap
    def profile(v: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
        state = state_of(world, jnp.zeros((1, 4), F32).at[0, 2].set(v), jnp.zeros((0, 2), F32))

        def body(c: tuple[CarState, jax.Array], _: None) -> tuple[tuple[CarState, jax.Array], None]:
            x, steps = c
            gentle = slow & (x.speeds <= F32(s0))
            accel = jnp.where(gentle, -world.max_accel * fraction, -world.max_accel)
            nxt = world.step(x, jnp.stack([accel, jnp.zeros(1, F32)], axis=-1))  # straight
            return (nxt, steps + (x.speeds[0] > 0)), None

        (end, steps), _ = jax.lax.scan(body, (state, jnp.int32(0)), None, length=400)
        reach, stop = world.backup_object.stopping_bounds(world, state.speeds)
        return jnp.abs(end.agents[0, 0]), steps, reach[0], stop[0]

    path, steps, reach, stop = map(np.asarray, profile(jnp.asarray(speeds)))
    assert (path <= reach).all()
    assert (steps <= stop).all()
    assert (reach - path).max() < 0.12 and (stop - steps).max() < 8, (
        (reach - path).max(),
        (stop - steps).max(),
    )  # close


def two_bodies(world: CarWorld, v: float, gap: np.ndarray, angle: float) -> CarState:
    """Car 0 at (1, 2) heading `angle` at speed v; obstacle 0 at (1, 2) + gap; the rest far."""
    agents = np.array(
        [[1.0, 2.0, v, angle]]
        + [[40.0 + 5 * i, -40.0, 0.0, 0.0] for i in range(world.n_agents - 1)]
    )
    obstacles = np.array(
        [np.array([1.0, 2.0]) + gap] + [[-40.0 - 5 * k, 40.0] for k in range(world.n_obstacles - 1)]
    )
    return state_of(world, agents, obstacles)


@pytest.mark.slow
@pytest.mark.parametrize("backup", ["swerve", "brake"])
def test_early_decision_at_its_edge_is_sound_and_decides_as_the_full_rollout(backup: str) -> None:
    """States a few float32 ulps either side of the rule's threshold distance: where the rule
    says sure, the full rollout (no early decision) finds the car recoverable, and MAMPS
    decides the same with and without the fast paths."""
    world = CarWorld(n_agents=2, n_obstacles=2, backup_policy=backup)  # type: ignore[arg-type]
    horizon = world.recovery_horizon
    sure = jax.jit(lambda s: world.recovers_within(s, jnp.int32(horizon - 1))[0])
    cases = []
    for v in (0.0, 0.05, 0.3, 1.0, 1.7, 3.0):
        for angle in (0.0, 0.7, np.pi):  # heading at the obstacle, past it, away from it
            lo, hi = np.float32(0.0), np.float32(20.0)
            for _ in range(60):  # bisection on the distance to the obstacle along +x
                mid = np.float32((lo + hi) / 2)
                if bool(sure(two_bodies(world, v, np.array([mid, 0.0]), angle))):
                    hi = mid
                else:
                    lo = mid
            edge = hi
            for k in range(-3, 4):
                d = edge
                for _ in range(abs(k)):
                    d = np.nextafter(d, np.float32(100 if k > 0 else -1))
                cases.append(two_bodies(world, v, np.array([d, 0.0]), angle))
    states = jax.tree.map(lambda *x: jnp.stack(x), *cases)
    said = np.asarray(jax.vmap(sure)(states))
    assert said.any() and not said.all()

    @jax.jit
    @jax.vmap
    def full(state: CarState) -> jax.Array:
        safe0 = world.safe(state)
        end = backup_rollout(world, state, safe0, safe0 & world.stable(state), horizon, early=False)
        return end.recoverable[0]

    assert np.asarray(full(states))[said].all()
    proposed = jnp.tile(jnp.array([[1.0, 0.3]], F32), (len(cases), 2, 1))
    assert_same_decisions(world, "mamps", states, proposed)


@pytest.mark.slow
def test_early_decision_respects_short_horizons() -> None:
    """A lone car that could never stop within a short horizon is never decided early."""
    world = CarWorld(n_agents=1, n_obstacles=1)
    cases = [
        two_bodies(world, v, np.array([30.0, 30.0]), 0.0) for v in (0.0, 0.2, 1.0, 2.0, 2.975, 3.0)
    ]
    states = jax.tree.map(lambda *x: jnp.stack(x), *cases)
    proposed = jnp.zeros((len(cases), 1, 2), F32)
    for horizon in (1, 60, 120, 121, 241, 242):
        fast = jax.jit(jax.vmap(Shield(world, "mamps", horizon)))(states, proposed)[1]
        slow = jax.jit(jax.vmap(Shield(plain(world), "mamps", horizon)))(states, proposed)[1]
        np.testing.assert_array_equal(fast.recoverable, slow.recoverable, err_msg=str(horizon))
        np.testing.assert_array_equal(fast.iterations, slow.iterations, err_msg=str(horizon))


@pytest.mark.slow
def test_early_decision_is_false_for_non_finite_states_and_disturbed_worlds() -> None:
    world = CarWorld(n_agents=3, n_obstacles=1)
    base = np.array([[0.0, 0.0, 0.1, 0.0], [20.0, 0.0, 0.0, 0.0], [-20.0, 0.0, 0.0, 0.0]])
    z = np.array([[0.0, 20.0]])
    steps = jnp.int32(100)
    assert np.asarray(world.recovers_within(state_of(world, base, z), steps)).all()
    for row, col, value in ((0, 2, np.nan), (0, 0, np.inf), (1, 0, np.nan), (0, 3, np.nan)):
        agents = base.copy()
        agents[row, col] = value
        got = np.asarray(world.recovers_within(state_of(world, agents, z), steps))
        assert not got[0], (row, col, value)  # car 0 itself or a neighbour is not finite
    assert not np.asarray(
        world.recovers_within(state_of(world, base, np.array([[np.nan, 0]])), steps)
    ).any()
    disturbed = CarWorld(n_agents=3, n_obstacles=1, disturbance=0.1, backup_policy="brake")
    assert not np.asarray(disturbed.recovers_within(state_of(disturbed, base, z), steps)).any()


@pytest.mark.slow
def test_check_system_catches_an_early_decision_that_decides_otherwise() -> None:
    # check_system compares `recovers_within` with the full rollout on every state it is
    # given; test_shield's check_system test passes it on every backup's world with these
    # crowds in its batch. Here, a world whose early decision lies is refused.
    class Wrong(CarWorld):
        def recovers_within(self, state: CarState, steps: jax.Array) -> jax.Array:
            return jnp.ones(self.n_agents, bool)  # claims everyone

    wrong = Wrong(n_agents=4, n_obstacles=4, backup_policy="brake")
    states, _ = crowded_states(wrong, 200, seed=6)
    with pytest.raises(ValueError, match="recovers_within decides otherwise"):
        check_system(wrong, states)
