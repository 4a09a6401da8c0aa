"""The field's safety filters beside the shield: the CBF-QP's constraints at its solution, the
CBF's linearisation against the world's own step, ORCA's velocities against RVO2 called
directly, bad input, and the commands that run them."""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mamps.cars import CarState, CarWorld
from mamps.cli import main
from mamps.experiments import parse_methods
from mamps.filters import CBFFilter, OrcaFilter, make_filter
from mamps.filters import cbf as cbf_module
from mamps.filters import orca as orca_module

pyrvo = pytest.importorskip("pyrvo")

WORLD = CarWorld(n_agents=3, n_obstacles=3)
BATCH = 48


def random_states(world: CarWorld, count: int, seed: int = 0) -> CarState:
    """Reset states with random speeds and headings (many of them near contact)."""
    keys = jax.random.split(jax.random.key(seed), count)
    states = jax.vmap(world.reset)(keys)
    k1, k2 = jax.random.split(jax.random.key(seed + 1))
    speeds = jax.random.uniform(k1, (count, world.n_agents), maxval=world.max_speed)
    headings = jax.random.uniform(k2, (count, world.n_agents), minval=-np.pi, maxval=np.pi)
    agents = states.agents.at[..., 2].set(speeds).at[..., 3].set(headings)
    return CarState(
        agents=agents,
        goals=states.goals,
        obstacles=states.obstacles,
        t=states.t,
        invalid_action=states.invalid_action,
        steer=states.steer,
    )


def random_actions(world: CarWorld, count: int, seed: int = 2) -> jax.Array:
    high = jnp.asarray([world.max_accel, world.max_steer])
    return jax.random.uniform(
        jax.random.key(seed), (count, world.n_agents, 2), minval=-high, maxval=high
    )


@pytest.fixture(scope="module", params=["cbf", "cbf-dec"])
def solved(request):
    """(filter, states, proposals, solutions, actions, infos, QPs) of one batch, compiled once."""
    filt = make_filter(WORLD, request.param)
    states, proposed = random_states(WORLD, BATCH), random_actions(WORLD, BATCH)

    def both(s: CarState, p: jax.Array):
        return filt.solution(s, p), filt(s, p), filt.qps(s, p)

    sol, (actions, info), qps = jax.jit(jax.vmap(both))(states, proposed)
    return filt, states, proposed, jax.device_get(sol), actions, info, jax.device_get(qps)


@pytest.mark.slow
def test_the_qp_constraints_hold_at_its_solution(solved):
    filt, states, proposed, sol, actions, info, _ = solved
    lower, upper = jax.vmap(lambda s: cbf_module.input_bounds(WORLD, s))(states)
    u = np.asarray(sol.u)
    assert np.all(sol.solved)
    assert np.all(u >= np.asarray(lower) - 1e-4) and np.all(u <= np.asarray(upper) + 1e-4)
    lhs = np.einsum("bcn,bn->bc", sol.coeffs, u.reshape(BATCH, -1)) + sol.slack + sol.rhs
    assert lhs.min() >= -1e-3 * (1 + np.abs(sol.rhs).max())
    assert np.all(sol.slack >= 0)
    # where a QP is feasible, its rows hold with no slack; the others report their slack
    slack = sol.slack.reshape(BATCH, -1)
    if filt.decentralised:
        per_car = slack.reshape(BATCH, WORLD.n_agents, -1).max(-1)
        np.testing.assert_array_equal(sol.feasible, per_car <= cbf_module.SLACK_TOLERANCE)
    else:
        feasible = slack.max(-1) <= cbf_module.SLACK_TOLERANCE
        np.testing.assert_array_equal(sol.feasible, feasible[:, None].repeat(WORLD.n_agents, 1))
    assert 0 < np.mean(sol.feasible) < 1  # both kinds occur on these states
    np.testing.assert_array_equal(info.certified, np.all(sol.feasible, axis=1))
    # the executed actions are the solution's, within the box
    np.testing.assert_allclose(
        actions, jax.vmap(lambda x: cbf_module.to_actions(WORLD, x))(sol.u), atol=1e-6
    )
    assert np.all(np.abs(actions[..., 0]) <= WORLD.max_accel)
    assert np.all(np.abs(actions[..., 1]) <= WORLD.max_steer + 1e-6)


@pytest.mark.slow
def test_a_proposal_that_meets_every_row_is_kept_exactly(solved):
    filt, states, proposed, sol, actions, info, _ = solved
    u_ref = jax.vmap(lambda p: cbf_module.to_inputs(WORLD, p))(proposed)
    lower, upper = jax.vmap(lambda s: cbf_module.input_bounds(WORLD, s))(states)
    rows = np.einsum("bcn,bn->bc", sol.coeffs, np.asarray(u_ref).reshape(BATCH, -1)) + sol.rhs
    in_box = np.all((u_ref >= lower) & (u_ref <= upper), axis=(1, 2))
    kept = np.all(rows >= 0, axis=1) & in_box
    assert kept.any()
    np.testing.assert_allclose(np.asarray(sol.u)[kept], np.asarray(u_ref)[kept], atol=1e-6)
    assert np.all(np.asarray(info.use_learned)[kept])


def test_the_stacked_qps_are_those_the_filter_solves(solved):
    """`CBFFilter.qps` (the solver benchmark's QPs) holds the rows the solution meets."""
    filt, _, _, sol, _, _, qps = solved
    n = WORLD.n_agents
    u, slack = np.asarray(sol.u), np.asarray(sol.slack).reshape(BATCH, -1)
    if filt.decentralised:  # car i's QP: its inputs, then its k slacks
        x = np.concatenate([u, slack.reshape(BATCH, n, -1)], axis=-1)
    else:
        x = np.concatenate([u.reshape(BATCH, -1), slack], axis=-1)[:, None]
    assert qps.q_lin.shape == x.shape == (BATCH, n if filt.decentralised else 1, x.shape[-1])
    residual = np.einsum("bqrx,bqx->bqr", qps.g, x) - qps.h
    assert residual.max() <= 1e-3 * (1 + np.abs(qps.h).max())
    cbf_rows = slack.shape[-1] // (n if filt.decentralised else 1)
    assert np.any(residual[..., :cbf_rows] > -1e-3)  # some CBF rows are active


@pytest.mark.slow
def test_the_cbf_rows_are_the_second_derivative_of_the_distance_under_the_step():
    """h'' + 2 alpha h' + alpha^2 h of the rows against finite differences of world.step."""
    world = CarWorld(n_agents=2, n_obstacles=1, dt=1e-3)
    state = world.make_state(
        agents=jnp.asarray([[0.0, 0.0, 1.2, 0.3], [0.6, 0.2, 0.8, 2.5]]),
        goals=jnp.zeros((2, 2)),
        obstacles=jnp.asarray([[0.1, 0.5]]),
    )
    u = jnp.asarray([[0.4, -0.5], [-0.7, 0.9]])
    actions = cbf_module.to_actions(world, u)
    alpha = 2.0
    sol = cbf_module.central_solution(world, state, u, alpha)
    s1 = world.step(state, actions)
    s2 = world.step(s1, actions)
    pairs = [(0, 1), (0, 2), (1, 2)]  # the central QP's rows: car pair, then car-obstacle
    for row, (i, j) in enumerate(pairs):

        def h(s: CarState, i=i, j=j) -> float:
            objects = np.concatenate([np.asarray(s.positions), np.asarray(s.obstacles)])
            clear = world.agent_clearance if j < 2 else world.obstacle_clearance
            d = objects[i] - objects[j]
            return float(d @ d - clear * clear)

        h0, h1, h2 = h(state), h(s1), h(s2)
        dt = world.dt
        h_dot = (h1 - h0) / dt
        h_ddot = (h2 - 2 * h1 + h0) / dt**2
        predicted = float(sol.coeffs[row] @ u.ravel() + sol.rhs[row])
        measured = h_ddot + 2 * alpha * h_dot + alpha**2 * h0
        assert predicted == pytest.approx(measured, rel=0.02, abs=0.05)


def test_orca_velocities_are_rvo2s_for_a_hand_built_scene():
    world = CarWorld(n_agents=3, n_obstacles=2)
    agents = jnp.asarray([[-0.5, 0.0, 1.0, 0.0], [0.5, 0.05, 1.5, np.pi], [0.0, -0.6, 0.5, 1.4]])
    obstacles = jnp.asarray([[0.0, 0.45], [0.6, -0.5]])
    state = world.make_state(agents=agents, goals=jnp.zeros((3, 2)), obstacles=obstacles)
    proposed = jnp.asarray([[1.0, 0.1], [0.5, -0.2], [-0.3, 0.0]])
    filt = OrcaFilter(world)
    preferred, velocities = jax.jit(filt.velocities)(state, proposed)

    # RVO2 called directly, with the parameters of docs/filters.md
    sim = pyrvo.RVOSimulator(0.025, 3.0, 10, 1.0, 0.5, 0.11, 3.0)
    sides, radius = 8, 0.11 / math.cos(math.pi / 8)
    for c in np.asarray(obstacles, float):
        sim.add_obstacle(
            [
                (
                    c[0] + radius * math.cos(2 * math.pi * k / sides),
                    c[1] + radius * math.sin(2 * math.pi * k / sides),
                )
                for k in range(sides)
            ]
        )
    sim.process_obstacles()
    for a, p, pref in zip(
        np.asarray(agents, float), proposed, np.asarray(preferred, float), strict=True
    ):
        i = sim.add_agent((a[0], a[1]))
        sim.set_agent_velocity(i, (a[2] * math.cos(a[3]), a[2] * math.sin(a[3])))
        sim.set_agent_pref_velocity(i, (pref[0], pref[1]))
        # the preferred velocity is the speed and heading after the proposed step
        v = min(max(a[2] + float(p[0]) * world.dt, 0.0), world.max_speed)
        theta = a[3] + a[2] / world.wheelbase * math.tan(float(p[1])) * world.dt
        np.testing.assert_allclose(pref, [v * math.cos(theta), v * math.sin(theta)], atol=1e-5)
    sim.do_step()
    expected = np.asarray([sim.get_agent_velocity(i).to_tuple() for i in range(3)])
    np.testing.assert_allclose(velocities, expected, atol=1e-5)
    assert not np.allclose(expected, preferred, atol=1e-3)  # ORCA changed something here

    # batched (the episodes' vmap): each scene's velocities, and the tracker's actions
    pair = jax.tree.map(lambda a: jnp.stack([a, a]), state)
    batched = jax.jit(jax.vmap(filt.velocities))(pair, jnp.stack([proposed, proposed]))[1]
    np.testing.assert_allclose(batched[1], expected, atol=1e-5)
    same = orca_module.track(world, state, preferred)
    np.testing.assert_allclose(same, proposed, atol=1e-4)  # ORCA's "no change" keeps it


def test_kept_rvo2_simulators_give_a_fresh_simulators_velocities():
    world = CarWorld(n_agents=6, n_obstacles=4)
    params = orca_module.parameters(world)
    kept = orca_module.KeptSimulators(params)
    starts = [world.reset(jax.random.key(k)) for k in range(2)]
    obstacles = [np.asarray(s.obstacles) for s in starts]
    positions = [np.asarray(s.positions, float) for s in starts]
    velocities = [np.zeros((6, 2)) for _ in starts]
    rng = np.random.default_rng(0)
    changed = 0
    for _ in range(25):
        for k in range(2):  # two episodes interleaved, as in a batch of episodes
            preferred = velocities[k] + rng.uniform(-0.5, 0.5, (6, 2))
            args = (positions[k], velocities[k], preferred, obstacles[k])
            fresh = orca_module.orca_velocities(params, *args)
            np.testing.assert_array_equal(kept(*args), fresh)
            changed += not np.allclose(fresh, preferred, atol=1e-3)
            velocities[k] = fresh.astype(float)
            positions[k] = positions[k] + 4 * world.dt * velocities[k]
    assert len(kept) == 2 and changed > 5  # one simulator per layout; ORCA acted
    # beyond its budget of agents and obstacle vertices the least recently used one goes
    small = orca_module.KeptSimulators(params, objects=6 + 4 * params.sides)
    for k in (0, 1, 0):
        args = (positions[k], velocities[k], velocities[k], obstacles[k])
        np.testing.assert_array_equal(small(*args), orca_module.orca_velocities(params, *args))
    assert len(small) == 1


@pytest.mark.slow
@pytest.mark.parametrize("method", ["cbf", "cbf-dec", "orca"])
def test_bad_input_is_refused_or_handled_like_the_shields(method):
    filt = make_filter(WORLD, method)
    state = WORLD.reset(jax.random.key(3))
    with pytest.raises(
        ValueError, match=r"proposed has shape \(3, 3\); this system needs \(3, 2\)"
    ):
        filt(state, jnp.zeros((3, 3)))
    proposed = jnp.asarray([[1.0, 0.2], [jnp.nan, 0.0], [0.5, jnp.inf]])
    actions, info = jax.jit(filt)(state, proposed)
    assert np.all(np.isfinite(actions))
    assert np.all(np.abs(actions) <= np.asarray([WORLD.max_accel, WORLD.max_steer]) + 1e-6)
    assert not info.use_learned[1] and not info.use_learned[2]


def test_unknown_and_unsupported_methods_are_refused():
    with pytest.raises(ValueError, match="method='cbff' is unknown; choose one of none, naive"):
        make_filter(WORLD, "cbff")
    with pytest.raises(ValueError, match="unknown method cbff; choose from none, naive, mamps"):
        parse_methods("none,cbff")
    assert parse_methods("none,mamps,cbf,cbf-dec,orca")[2:] == ("cbf", "cbf-dec", "orca")
    with pytest.raises(ValueError, match="supports N <= 16; this world has N=17. Use 'cbf-dec'"):
        make_filter(CarWorld(n_agents=17, n_obstacles=0, arena_half_width=3.0), "cbf")
    with pytest.raises(ValueError, match="alpha=-1.0 is invalid"):
        CBFFilter(WORLD, alpha=-1.0)
    assert make_filter(WORLD, None) is None


@pytest.mark.slow
def test_the_commands_run_the_filters(tmp_path, capsys):
    report = tmp_path / "rows.json"
    main(
        [
            *("evaluate", "--agents", "2", "--obstacles", "1", "--policy", "goal"),
            *("--methods", "none,cbf-dec,orca", "--episodes", "2", "--episode-steps", "40"),
            *("--json", str(report)),
        ]
    )
    rows = json.loads(report.read_text())["rows"]
    assert [r["method"] for r in rows] == ["none", "cbf-dec", "orca"]
    assert 0 <= rows[1]["infeasible_fraction"] <= 1 and rows[1]["alpha"] == 5.0
    assert math.isnan(rows[0]["infeasible_fraction"]) and rows[2]["alpha"] is None
    assert "infeasible QP" in capsys.readouterr().out
    main(
        [
            *("compare", "--settings", "3A3O", "--policies", "goal", "--methods", "cbf"),
            *("--episodes", "2", "--alphas", "2,5", "--out", str(tmp_path / "cmp")),
        ]
    )
    made = json.loads((tmp_path / "cmp" / "compare.json").read_text())["rows"]
    assert [(r["method"], r["alpha"]) for r in made] == [("cbf", 2.0), ("cbf", 5.0)]
    assert (tmp_path / "cmp" / "compare.png").stat().st_size > 0
    text = (tmp_path / "cmp" / "compare.md").read_text()
    assert "mamps compare --settings 3A3O --policies goal --methods cbf --episodes 2" in text
