"""Robust MAMPS: the guarantee under slips within the declared bound.

A `CarWorld(disturbance=D)` moves each car after its Euler update by any slip of length
<= D v dt; a shield simulating a world with bound D2 certifies only what is recoverable for
every slip up to D2. Tested here: the robust Theorem 1 as a hypothesis property (stable
starts, hostile policies, adversarial and random slips: never unsafe, always certified),
that D = 0 is the exact world and shield bit for bit, that a shield assuming less than the
world does (D2 < D) lets a car be pushed into an obstacle, the swerve's determinacy rule, and
the command line's flags, records and refusals.
"""

from __future__ import annotations

import dataclasses
import functools
import json

import equinox as eqx
import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings

from mamps import baselines
from mamps.cars import CarState, CarWorld, robust
from mamps.cars.backups import swerve_steer
from mamps.cli import main
from mamps.disturbances import adversarial_slip, make_disturbance, random_slip
from mamps.episode import episode_keys, outcomes, run_episodes, shielded_step
from mamps.shield import Shield
from memories import steering_memory

STEPS = 120
"""Episode length of the property's episodes (past the first encounters of 4A4O)."""


def with_slip(state: CarState, slip: jax.Array) -> CarState:
    """`state` with its slips replaced."""
    return eqx.tree_at(lambda s: s.slip, state, jnp.asarray(slip, jnp.float32))


@functools.cache
def robust_episodes(backup: str, mode: str, disturbance: float, policy: str):
    """One compiled program: a batch of 4A4O episodes under robust MAMPS (D2 = D)."""
    world = CarWorld(n_agents=4, n_obstacles=4, backup_policy=backup, disturbance=disturbance)
    shield = Shield(world, method="mamps")
    disturb = make_disturbance(world, mode)
    act = baselines.SCRIPTED[policy](world)

    def run(keys: jax.Array):
        return run_episodes(world, act, shield, keys, steps=STEPS, disturb=disturb)

    return run


@pytest.fixture(scope="module")
def moving_states() -> CarState:
    """96 mid-episode 4A4O states (16 episodes x 6 times) of the adversarial policy under
    robust MAMPS with random slips (D = 0.1): cars in motion among each other. The episodes
    are those of the robust Theorem 1 test's brake case (its compiled program), 8 at a time."""
    run = robust_episodes("brake", "random", 0.1, "adversarial")
    halves = [run(episode_keys(seed, 8)) for seed in (3, 4)]
    agents = np.concatenate([h.steps.agents[:, 19::20] for h in halves]).reshape(-1, 4, 4)
    start = jax.tree.map(lambda *x: np.concatenate(x), *(h.start for h in halves))
    count = agents.shape[0]
    assert count == 96
    assert np.mean(agents[..., 2] > 0.2) > 0.15  # cars in motion: the rollouts are long
    return CarState(
        agents=jnp.asarray(agents),
        goals=jnp.asarray(np.repeat(start.goals, 6, axis=0)),
        obstacles=jnp.asarray(np.repeat(start.obstacles, 6, axis=0)),
        t=jnp.zeros(count, jnp.int32),
        invalid_action=jnp.zeros(agents.shape[:2], bool),
    )


@pytest.mark.slow
@pytest.mark.parametrize(
    ("backup", "disturbance"),
    [("brake", 0.1), ("swerve", 0.05), ("committed", 0.05), ("planned", 0.05)],
    ids=["brake", "swerve", "committed", "planned"],
)
@pytest.mark.parametrize("mode", ["adversarial", "random"])
@settings(max_examples=3, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1))
def test_robust_theorem_1(backup, disturbance, mode, seed):
    """From stable starts, under slips within the bound: never unsafe, every step certified.

    The adversarial policy (full throttle at the nearest car) keeps the shield at work on
    every step; the NaN policy is in the experiment (docs/robust.md).
    """
    policy = "adversarial"
    run = robust_episodes(backup, mode, disturbance, policy)
    episodes = run(episode_keys(seed, 8))
    out = outcomes(episodes)
    assert bool(np.all(out.safe)), f"a contact under robust MAMPS (seed {seed})"
    assert bool(np.all(episodes.steps.certified))
    # the slips were real: the disturbed world left the nominal one
    if policy == "adversarial":
        assert np.any(episodes.steps.agents[..., 2] > 0)


@pytest.mark.slow
@pytest.mark.xdist_group("robust_states")
def test_robust_decisions_hold_for_every_slip_sequence(moving_states):
    """A certified decision's backup rollout stays safe under many slip sequences.

    For each state, the shield's actions, then the backup, stepped with adversarial, random
    and extreme (full bound, random direction) slips for the whole horizon, judged with the
    bare swept check.
    """
    world = CarWorld(n_agents=4, n_obstacles=4, backup_policy="brake", disturbance=0.1)
    shield = Shield(world, method="mamps")
    judge = dataclasses.replace(world, disturbance=0.0)
    policy = baselines.adversarial_policy(world)
    states, count = moving_states, moving_states.agents.shape[0]

    def extreme(state, key):
        angle = jax.random.uniform(key, (world.n_agents,), minval=-jnp.pi, maxval=jnp.pi)
        bound = world.disturbance * world.dt * state.speeds
        return bound[:, None] * jnp.stack([jnp.cos(angle), jnp.sin(angle)], axis=-1)

    def tail(state, key, disturb):
        proposed = policy(state, key)
        actions, info = shield(state, proposed)

        def body(carry, k):
            s, a, ok = carry
            nxt = world.step(s, a, disturb(s, k))
            ok = ok & judge.safe_step(s, nxt)
            return (nxt, world.backup(nxt), ok), None

        start = (state, actions, jnp.ones(world.n_agents, bool))
        keys = jax.random.split(key, world.recovery_horizon)
        (last, _, ok), _ = jax.lax.scan(body, start, keys)
        return info.certified, ok, last.speeds

    for disturb in (adversarial_slip(world), random_slip(world), extreme):
        check = jax.jit(jax.vmap(lambda s, k, d=disturb: tail(s, k, d)))
        certified, ok, speeds = check(states, jax.random.split(jax.random.key(0), count))
        assert bool(jnp.all(certified))
        assert bool(jnp.all(ok)), np.argwhere(~np.asarray(ok))
        assert bool(jnp.all(speeds == 0))


def test_a_shield_assuming_less_than_the_world_lets_a_car_crash():
    """D2 = 0 on a D = 0.1 world: pushed towards the obstacle, a car hits it; D2 = D: never.

    One car driven at an obstacle at full throttle (the adversarial policy with one agent);
    the nominal shield brakes at the last recoverable moment, the slips push the car on.
    """
    world = CarWorld(
        n_agents=1, n_obstacles=1, backup_policy="brake", disturbance=0.1, episode_steps=200
    )
    start = world.make_state(
        agents=[[-0.8, 0.0, 0.0, 0.0]], goals=[[-0.8, 0.6]], obstacles=[[0.5, 0.0]]
    )
    policy = baselines.adversarial_policy(world)
    disturb = adversarial_slip(world)
    judge = dataclasses.replace(world, disturbance=0.0)

    def contacts(shield_disturbance: float) -> int:
        shield = Shield(dataclasses.replace(world, disturbance=shield_disturbance), "mamps")

        def body(state, t):
            key = jax.random.key(t)
            nxt, info = shielded_step(world, shield, state, policy(state, key), disturb(state, key))
            return nxt, (~judge.safe_step(state, nxt)[0], info.certified)

        _, (unsafe, _) = jax.lax.scan(body, start, jnp.arange(200))
        return int(jnp.sum(unsafe))

    assert contacts(0.0) > 0
    assert contacts(0.1) == 0


@pytest.mark.slow
@pytest.mark.xdist_group("robust_states")
def test_zero_disturbance_is_the_exact_world(moving_states):
    """D = 0: slips in a state are ignored and given slips are scaled to nothing, so the
    steps, the safety checks and the shield's decisions are those of the exact world."""
    world = CarWorld(n_agents=4, n_obstacles=4)
    assert world.disturbance == 0
    exact = moving_states
    slipped = with_slip(exact, jax.random.uniform(jax.random.key(2), exact.slip.shape))
    count = exact.agents.shape[0]
    proposed = jax.random.uniform(jax.random.key(3), (count, 4, 2), minval=-1, maxval=1)
    for method in ("mamps", "naive"):
        decide = jax.jit(jax.vmap(Shield(world, method)))
        a, info = decide(exact, proposed)
        b, info_b = decide(slipped, proposed)
        np.testing.assert_array_equal(a, b)
        for name in ("use_learned", "recoverable", "certified", "iterations"):
            np.testing.assert_array_equal(getattr(info, name), getattr(info_b, name))
    np.testing.assert_array_equal(jax.vmap(world.safe)(exact), jax.vmap(world.safe)(slipped))
    pushed = jax.vmap(world.step)(exact, proposed, jnp.ones((count, 4, 2)))
    plain = jax.vmap(world.step)(exact, proposed)
    np.testing.assert_array_equal(pushed.agents, plain.agents)
    np.testing.assert_array_equal(plain.slip, exact.slip)


@pytest.mark.slow
def test_the_disturbed_step_and_its_prediction():
    """Given slips move the positions by at most D v dt (non-finite ones: 0), and the
    prediction's slip grows by that bound plus the rounding allowance, for moving cars only."""
    world = CarWorld(n_agents=3, n_obstacles=1, backup_policy="brake", disturbance=0.2)
    state = world.make_state(
        agents=[[0.0, 0.0, 1.0, 0.0], [0.5, 0.5, 0.0, 1.0], [-0.5, 0.5, 2.0, 2.0]],
        goals=[[0.0, 0.8], [0.8, 0.0], [-0.8, -0.8]],
        obstacles=[[0.4, -0.4]],
    )
    actions = jnp.zeros((3, 2))
    nominal = world.step(state, actions)
    pushed = world.step(state, actions, jnp.asarray([[5.0, 0.0], [1.0, 1.0], [jnp.nan, 0.0]]))
    bound = 0.2 * world.dt * np.array([1.0, 0.0, 2.0], np.float32)
    moved = np.linalg.norm(np.asarray(pushed.agents[:, :2] - nominal.agents[:, :2]), axis=1)
    np.testing.assert_allclose(moved, [bound[0], 0.0, 0.0], atol=1e-6)
    np.testing.assert_array_equal(pushed.slip, state.slip)
    assert nominal.slip[1] == 0  # at rest: not moved, no slip
    assert np.all(np.asarray(nominal.slip) >= bound)
    assert np.all(np.asarray(nominal.slip) <= bound + 1e-5)
    for disturb in (adversarial_slip(world), random_slip(world)):
        w = disturb(state, jax.random.key(0))
        assert np.all(np.linalg.norm(np.asarray(w), axis=1) <= bound * (1 + 1e-6))
    towards = adversarial_slip(world)(state, jax.random.key(0))[0]  # nearest: the obstacle
    np.testing.assert_allclose(towards / np.linalg.norm(towards), [0.7071068, -0.7071068])


def test_slips_inflate_the_clearances():
    """A pair just clear of the clearance is unsafe once its slips could close the gap."""
    world = CarWorld(n_agents=2, n_obstacles=0, backup_policy="brake", disturbance=0.1)
    gap = world.agent_clearance + 0.01
    state = world.make_state(
        agents=[[0.0, 0.0, 0.0, 0.0], [gap, 0.0, 0.0, np.pi]], goals=[[0, 1], [1, 1]], obstacles=[]
    )
    assert bool(jnp.all(world.safe(state)))
    for slip, safe in (([0.004, 0.004], True), ([0.006, 0.005], False)):
        s = with_slip(state, jnp.asarray(slip, jnp.float32))
        assert bool(jnp.all(world.safe(s))) == safe
        assert bool(jnp.all(world.safe_step(s, s))) == safe
        assert bool(jnp.all(dataclasses.replace(world, safety="sampled").safe_step(s, s))) == safe


@pytest.mark.slow
def test_the_swerve_is_trusted_only_where_its_steering_is_determined():
    """An obstacle nearly dead ahead, or two at nearly the same distance: with slips that
    could change the swerve's choice the step counts as unsafe; with small slips it does not."""
    world = CarWorld(n_agents=1, n_obstacles=2, backup_policy="swerve", disturbance=0.05)
    moving = [[0.0, 0.0, 1.0, 0.0]]

    def determined(obstacles, slip):
        s = world.make_state(agents=moving, goals=[[0.0, 0.9]], obstacles=obstacles)
        s = with_slip(s, jnp.asarray([slip], jnp.float32))
        return bool(robust.swerve_determined(world, s)[0]), bool(world.safe_step(s, s)[0])

    far = [0.9, -0.9]
    assert determined([[0.6, 0.02], far], 0.01) == (True, True)  # clearly to the left
    assert determined([[0.6, 0.02], far], 0.03) == (False, False)  # may be on either side
    assert determined([[0.6, 0.3], [0.62, -0.3]], 0.005) == (True, True)  # nearest: sure
    assert determined([[0.6, 0.3], [0.605, -0.3]], 0.01) == (False, False)  # could swap
    assert determined([[-0.6, 0.0], [-0.5, 0.5]], 0.05) == (True, True)  # nothing ahead
    assert determined([[0.02, 0.6], far], 0.05)[0] is False  # may come ahead
    still = world.make_state(
        agents=[[0.0, 0.0, 0.0, 0.0]], goals=[[0, 0.9]], obstacles=[[0.6, 0.0], far]
    )
    assert bool(world.safe_step(still, still)[0])  # at rest: its steering moves nothing


def edge_states(count: int, seed: int) -> tuple[CarState, np.ndarray]:
    """`count` states of 3 cars and 3 obstacles built around car 0 (at the origin, random
    heading) to sit at the swerve's edges: objects a few slips from the line ahead (beside
    the car), from dead ahead, at nearly equal distances on one side or on both, or
    anywhere; slips up to 5 cm. Returns the states and car 0's headings."""
    rng = np.random.default_rng(seed)
    theta = rng.uniform(-np.pi, np.pi, count)
    slip = rng.uniform(0.0, 0.05, (count, 3)) * (rng.random((count, 3)) < 0.9)
    scale = rng.uniform(0.0, 2.5, (count, 5)) * slip[:, :1]  # offsets of a few slips
    kind = rng.integers(0, 4, (count, 5))
    side = rng.choice([-1.0, 1.0], (count, 5))
    dist = rng.uniform(0.25, 1.2, (count, 5))
    twin = rng.random(count) < 0.5  # object 2 at nearly object 1's distance
    dist[twin, 2] = dist[twin, 1] + rng.normal(0, 1, twin.sum()) * slip[twin, 0]
    same = rng.random(count) < 0.5  # ... and on the same side
    side[same, 2] = side[same, 1]
    ahead = np.where(
        kind == 0, scale * side, np.where(kind == 1, dist, rng.uniform(-1, 1, (count, 5)) * dist)
    )
    left = np.where(kind == 1, scale * side, np.sqrt(np.maximum(dist**2 - ahead**2, 0)) * side)
    left = np.where(kind == 0, dist * side, left)
    c, s_ = np.cos(theta)[:, None], np.sin(theta)[:, None]
    xy = np.stack([c * ahead - s_ * left, s_ * ahead + c * left], -1)  # world frame
    speeds = rng.uniform(0.0, 3.0, (count, 3))
    headings = np.concatenate([theta[:, None], rng.uniform(-np.pi, np.pi, (count, 2))], 1)
    positions = np.concatenate([np.zeros((count, 1, 2)), xy[:, :2]], 1)
    agents = np.concatenate([positions, speeds[..., None], headings[..., None]], -1)
    state = CarState(
        agents=jnp.asarray(agents, jnp.float32),
        goals=jnp.zeros((count, 3, 2), jnp.float32),
        obstacles=jnp.asarray(xy[:, 2:], jnp.float32),
        t=jnp.zeros(count, jnp.int32),
        invalid_action=jnp.zeros((count, 3), bool),
        slip=jnp.asarray(slip, jnp.float32),
    )
    return state, theta


@pytest.mark.slow
def test_where_the_swerve_is_determined_every_slip_steers_it_alike():
    """The determinacy rule is sound at its edges: on 4,000 states built to sit at them, for
    every car it calls determined, the steering at 48 perturbed positions per state (every
    car moved by up to its slip, among them the full slip along and across car 0's heading,
    the worst cases of the ahead and side tests) equals the nominal one. And it is not
    vacuous: it trusts most of these states, and distrusts some."""
    world = CarWorld(n_agents=3, n_obstacles=3, backup_policy="swerve", disturbance=0.05)
    states, theta = edge_states(4000, 0)
    rng = np.random.default_rng(1)
    along = np.stack([np.cos(theta), np.sin(theta)], -1)  # car 0's heading
    across = np.stack([-np.sin(theta), np.cos(theta)], -1)
    moves = []
    for k in range(48):
        if k < 16:  # every car along or across car 0's heading, each way
            basis = (along, across)[k % 2] * (1 if k % 4 < 2 else -1)
            signs = rng.choice([-1.0, 1.0], (len(theta), 3, 1))
            signs[:, 0] = 1.0
            unit = basis[:, None] * signs
            length = np.ones((len(theta), 3, 1))
        else:
            angle = rng.uniform(-np.pi, np.pi, (len(theta), 3))
            unit = np.stack([np.cos(angle), np.sin(angle)], -1)
            length = np.sqrt(rng.random((len(theta), 3, 1)))
        moves.append(unit * length * np.asarray(states.slip)[..., None])
    steer = jax.jit(jax.vmap(functools.partial(swerve_steer, world)))
    determined = np.asarray(
        jax.jit(jax.vmap(functools.partial(robust.swerve_determined, world)))(states)
    )
    nominal = np.asarray(steer(states))
    for move in moves:
        true = eqx.tree_at(
            lambda s: (s.agents, s.slip),
            states,
            (
                states.agents.at[..., :2].add(jnp.asarray(move, jnp.float32)),
                jnp.zeros_like(states.slip),
            ),
        )
        differs = np.asarray(steer(true)) != nominal
        assert not (differs & determined).any(), np.argwhere(differs & determined)[:5]
    assert 0.2 < determined.mean() < 0.95, determined.mean()


def test_a_slow_car_with_room_to_stop_need_not_know_its_steering():
    """Undetermined steering is fine where the car's stopping disc (whatever it steers,
    slips included) keeps clear of every other disc; a millimetre less room and it is not."""
    world = CarWorld(n_agents=1, n_obstacles=1, backup_policy="swerve", disturbance=0.05)
    speed, slip = 0.1, 0.02
    reach, _ = world.backup_object.stopping_bounds(world, jnp.asarray([speed], jnp.float32))
    radius = float(reach[0]) * 1.05 + slip
    for extra, clear in ((0.004, True), (-0.001, False)):
        x = world.obstacle_clearance + radius + extra
        s = world.make_state(
            agents=[[0.0, 0.0, speed, 0.0]], goals=[[0.0, 0.9]], obstacles=[[x, 0.0]]
        )
        s = with_slip(s, [slip])
        assert not bool(robust.swerve_determined(world, s)[0])  # dead ahead: which way is unsure
        assert bool(robust.clear_whatever_it_steers(world, s)[0]) == clear
        assert bool(world.safe_step(s, s)[0]) == clear


@pytest.mark.slow
def test_disturbance_flags_records_and_errors(tmp_path, capsys):
    """--disturbance, --disturbance-mode and --shield-disturbance reach the rows and files."""
    out, traj = tmp_path / "rows.json", tmp_path / "eps.npz"
    args = ["evaluate", "--agents", "2", "--obstacles", "1", "--policy", "adversarial"]
    args += ["--methods", "mamps", "--episodes", "2", "--backup", "brake"]
    main(
        [
            *args,
            "--disturbance",
            "0.05",
            "--disturbance-mode",
            "adversarial",
            "--shield-disturbance",
            "0.02",
            "--json",
            str(out),
            "--save-trajectories",
            str(traj),
        ]
    )
    row = json.loads(out.read_text())["rows"][0]
    assert (row["disturbance"], row["disturbance_mode"], row["shield_disturbance"]) == (
        0.05,
        "adversarial",
        0.02,
    )
    saved = np.load(traj)
    assert float(saved["disturbance"]) == 0.05 and float(saved["shield_disturbance"]) == 0.02
    assert str(saved["disturbance_mode"]) == "adversarial"
    main([*args, "--json", str(out), "--force"])
    row = json.loads(out.read_text())["rows"][0]
    assert (row["disturbance"], row["disturbance_mode"], row["shield_disturbance"]) == (
        0.0,
        "none",
        0.0,
    )
    for flag, value in (
        ("--disturbance", "-0.1"),
        ("--disturbance", "nan"),
        ("--shield-disturbance", "inf"),
        ("--shield-disturbance", "-1"),
    ):
        capsys.readouterr()
        with pytest.raises(SystemExit) as exited:
            main([*args, flag, value])
        assert exited.value.code == 2
        err = capsys.readouterr().err
        assert err.startswith(f"mamps: error: {flag} ") and "finite number >= 0" in err, err
    with pytest.raises(ValueError, match="disturbance=-1"):
        CarWorld(disturbance=-1.0)
    with pytest.raises(ValueError, match="broad_phase"):
        CarWorld(backup_policy="brake", broad_phase="on", disturbance=0.1)
    assert not CarWorld(
        n_agents=64, n_obstacles=0, arena_half_width=4.0, backup_policy="brake", disturbance=0.1
    ).uses_broad_phase
    with pytest.raises(ValueError, match="disturbance_mode"):
        make_disturbance(CarWorld(), "sideways")


@pytest.mark.slow
def test_evaluate_runs_the_committed_backup_with_its_memory(tmp_path):
    """`mamps evaluate --backup committed` under slips: the row names the backup, every agent
    safe and every action certified, and the latency states carry the steering memory."""
    out = tmp_path / "rows.json"
    main(
        [
            *["evaluate", "--agents", "2", "--obstacles", "1", "--policy", "adversarial"],
            *["--methods", "mamps", "--episodes", "4", "--backup", "committed"],
            *["--disturbance", "0.05", "--disturbance-mode", "adversarial", "--json", str(out)],
        ]
    )
    row = json.loads(out.read_text())["rows"][0]
    assert row["backup"] == "committed" and row["shield_disturbance"] == 0.05
    assert row["pr_safe"] == 1.0 and row["certified_fraction"] == 1.0
    assert row["latency_us_median"] > 0


@pytest.mark.slow
@pytest.mark.xdist_group("robust_states")
@pytest.mark.parametrize("backup", ["brake", "swerve", "committed", "planned"])
def test_the_disturbed_model_meets_the_theorems_assumptions(backup, moving_states):
    """`check_system` on a D > 0 world with slips in its states: stable within safe,
    safe_step implies safe(next), step_checks agreement, and every agent unsafe or stable
    within the horizon."""
    from mamps import check_system

    world = CarWorld(n_agents=4, n_obstacles=4, backup_policy=backup, disturbance=0.05)
    s = moving_states
    states = with_slip(s, jax.random.uniform(jax.random.key(0), s.slip.shape, maxval=0.02))
    memory = steering_memory(world, s.slip.shape, seed=1)
    if memory is not None:
        states = dataclasses.replace(states, steer=jnp.asarray(memory))
    check_system(world, states)
