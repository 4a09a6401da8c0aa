"""Evaluation: metrics against hand counts, paired episodes, trajectories, the CLI."""

from __future__ import annotations

import csv
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mamps.cars import CarState, CarWorld
from mamps.episode import STUCK_STEPS, Episode, StepRecord, episode_keys, outcomes, run_episodes
from mamps.evaluate import episode_rows, summarize, wilson_interval
from mamps.experiments import (
    EvaluateCommand,
    ReproduceCommand,
    evaluate_command,
    evaluate_setting,
    markdown_table,
    parse_methods,
    parse_settings,
    reproduce_command,
    write_csv,
)
from mamps.outputs import OutputExistsError
from mamps.shield import make_shield


def _episodes(
    reached: np.ndarray,
    *,
    speeds: np.ndarray | None = None,
    safe: np.ndarray | None = None,
    safe_sampled: np.ndarray | None = None,
    use_learned: np.ndarray | None = None,
    iterations: np.ndarray | None = None,
    certified: np.ndarray | None = None,
    start_reached: np.ndarray | None = None,
) -> Episode:
    """Hand-built episodes (e, t, n) = reached.shape; what is not given is benign."""
    e, t, n = reached.shape
    agents = np.zeros((e, t, n, 4), np.float32)
    if speeds is not None:
        agents[..., 2] = speeds
    steps = StepRecord(
        agents=agents,
        actions=np.zeros((e, t, n, 2), np.float32),
        use_learned=np.ones((e, t, n), bool) if use_learned is None else use_learned,
        safe=np.ones((e, t, n), bool) if safe is None else safe,
        safe_sampled=np.ones((e, t, n), bool) if safe_sampled is None else safe_sampled,
        reached=reached,
        reward=np.arange(e * t * n, dtype=np.float32).reshape(e, t, n),
        iterations=np.ones((e, t), np.int32) if iterations is None else iterations,
        certified=np.ones((e, t), bool) if certified is None else certified,
    )
    start = CarState(
        agents=np.zeros((e, n, 4), np.float32),
        goals=np.zeros((e, n, 2)),
        obstacles=np.zeros((e, 1, 2)),
        t=np.zeros(e, np.int32),
        invalid_action=np.zeros((e, n), bool),
    )
    return Episode(
        start=start,
        start_safe=np.ones((e, n), bool),
        start_reached=np.zeros((e, n), bool) if start_reached is None else start_reached,
        steps=steps,
    )


def _hand_episodes() -> Episode:
    """Two episodes, two agents, three steps, with known outcomes."""
    e, t, n = 2, 3, 2
    safe = np.ones((e, t, n), bool)
    safe[0, 1, 1] = False  # episode 0: agent 1 touches something at step 1
    safe_sampled = safe.copy()
    safe_sampled[0, 1, 1] = True  # ... between two samples only
    reached = np.zeros((e, t, n), bool)
    reached[1, 2, 0] = True  # episode 1: agent 0 reaches its goal at the end
    reached[1, 0, 1] = True  # ... agent 1 passes over its goal early
    use_learned = np.ones((e, t, n), bool)
    use_learned[0, :, 0] = False  # episode 0: agent 0 on the backup for 3 steps
    return _episodes(
        reached,
        safe=safe,
        safe_sampled=safe_sampled,
        use_learned=use_learned,
        iterations=np.array([[1, 2, 1], [1, 1, 1]], np.int32),
        certified=np.array([[True, True, False], [True, True, True]]),
    )


T_LIVE = STUCK_STEPS + 20


def _liveness_episodes() -> Episode:
    """Two episodes, four agents, STUCK_STEPS + 20 steps, with known liveness outcomes."""
    e, t, n = 2, T_LIVE, 4
    speeds = np.zeros((e, t, n), np.float32)
    reached = np.zeros((e, t, n), bool)
    start_reached = np.zeros((e, n), bool)
    use_learned = np.ones((e, t, n), bool)
    # Episode 0.
    speeds[0, : t - STUCK_STEPS, 0] = 0.5  # agent 0: at rest for the last 100 steps: stuck
    use_learned[0, 20:50, 0] = False  # ... 30 steps on the backup
    speeds[0, : t - STUCK_STEPS + 1, 1] = 0.5  # agent 1: at rest for 99 of them: not stuck
    reached[0, 9:, 2] = True  # agent 2: arrives at step 10 and rests there: not stuck
    start_reached[0, 3] = True  # agent 3: at its goal from the start, at rest: 0 steps
    reached[0, :, 3] = True
    # Episode 1.
    reached[1, [0, 50], 0] = True  # agent 0: passes over its goal at steps 1 and 51
    speeds[1, -1, 1] = 0.1  # agent 1: moves at the last step only: not stuck
    # agent 2: never reached, never moves: stuck
    speeds[1, :, 3] = 1e-7  # agent 3: creeps (not exactly at rest): not stuck
    return _episodes(reached, speeds=speeds, use_learned=use_learned, start_reached=start_reached)


def test_metrics_match_hand_counts():
    rows = episode_rows(_hand_episodes())
    assert [r["agents_safe"] for r in rows] == [1, 2]
    assert [r["agents_safe_sampled"] for r in rows] == [2, 2]
    assert [r["agents_reached"] for r in rows] == [0, 2]
    assert [r["backup_steps"] for r in rows] == [3, 0]
    # Episodes shorter than STUCK_STEPS never count as stuck, even at rest throughout.
    assert [r["agents_stuck"] for r in rows] == [0, 0]
    assert [r["steps_to_goal_sum"] for r in rows] == [0, 3 + 1]
    s = summarize(rows)
    assert s["pr_safe"] == pytest.approx(3 / 4)
    assert s["pr_safe_sampled"] == pytest.approx(1.0)
    assert s["pr_goal"] == pytest.approx(2 / 4)
    assert s["pr_stuck"] == 0.0
    assert s["mean_steps_to_goal"] == pytest.approx(4 / 2)  # over the two that reached
    assert s["backup_fraction"] == pytest.approx(3 / 12)
    assert s["mean_iterations"] == pytest.approx(7 / 6)
    assert s["certified_fraction"] == pytest.approx(5 / 6)
    total = np.arange(12).sum()
    assert s["mean_return"] == pytest.approx(total / 4)  # per agent-episode: 2 x 2
    lo, hi = s["pr_safe_ci"]
    assert lo < 0.75 < hi
    assert np.isnan(summarize(rows[:1])["mean_steps_to_goal"])  # nobody reached


def test_liveness_metrics_match_hand_counts():
    rows = episode_rows(_liveness_episodes())
    assert [r["agents_stuck"] for r in rows] == [1, 1]
    assert [r["agents_reached"] for r in rows] == [2, 1]
    assert [r["steps_to_goal_sum"] for r in rows] == [10 + 0, 1]
    s = summarize(rows)
    assert s["pr_stuck"] == pytest.approx(2 / 8)
    lo, hi = s["pr_stuck_ci"]
    assert lo < 2 / 8 < hi
    assert s["mean_steps_to_goal"] == pytest.approx(11 / 3)
    assert s["backup_fraction"] == pytest.approx(30 / (8 * T_LIVE))


@pytest.mark.slow
def test_outcomes_of_hand_built_episodes():
    out = outcomes(_liveness_episodes())
    np.testing.assert_array_equal(
        out.stuck, [[True, False, False, False], [False, False, True, False]]
    )
    np.testing.assert_array_equal(out.steps_to_goal, [[-1, -1, 10, 0], [1, -1, -1, -1]])
    np.testing.assert_array_equal(out.backup_steps, [[30, 0, 0, 0], [0, 0, 0, 0]])
    assert out.n_steps == T_LIVE
    assert out.pr_stuck == pytest.approx(2 / 8)
    assert out.pr_goal == pytest.approx(3 / 8)
    assert out.mean_steps_to_goal == pytest.approx(11 / 3)
    assert out.intervention_rate == pytest.approx(30 / (8 * T_LIVE))
    short = outcomes(_hand_episodes())
    assert not np.any(short.stuck) and short.pr_stuck == 0.0
    np.testing.assert_array_equal(short.steps_to_goal, [[-1, -1], [3, 1]])
    assert short.mean_steps_to_goal == pytest.approx(2.0)
    assert short.intervention_rate == pytest.approx(3 / 12)
    first = outcomes(jax.tree.map(lambda a: a[:1], _hand_episodes()))
    assert np.isnan(first.mean_steps_to_goal)  # nobody reached


def test_markdown_table_and_csv_carry_the_liveness_metrics(tmp_path):
    rows = episode_rows(_liveness_episodes())
    head = {"agents": 4, "obstacles": 1, "policy": "goal", "method": "mamps", "backup": "brake"}
    summary = {**head, **summarize(rows), "latency_us_median": 1.0, "latency_us_p99": 2.0}
    table = markdown_table([summary]).splitlines()
    columns = [c.strip() for c in table[0].strip("|").split("|")]
    cells = dict(zip(columns, (c.strip() for c in table[2].strip("|").split("|")), strict=True))
    assert len(table[1].split("|")) == len(table[0].split("|"))
    assert cells["Pr(stuck) [95% CI]"].startswith("0.250 [")
    assert cells["steps to goal"] == "3.7"
    path = tmp_path / "episodes.csv"
    write_csv(path, [{**head, **row} for row in rows])
    with path.open() as f:
        read = list(csv.DictReader(f))
    assert [int(r["agents_stuck"]) for r in read] == [1, 1]
    assert [int(r["steps_to_goal_sum"]) for r in read] == [10, 1]
    assert {r["backup"] for r in read} == {"brake"}


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    lo, hi = wilson_interval(50, 100)
    assert lo == pytest.approx(0.4038, abs=1e-4) and hi == pytest.approx(0.5962, abs=1e-4)
    with pytest.raises(ValueError):
        wilson_interval(0, 0)


def test_bad_methods_and_policy_raise():
    with pytest.raises(ValueError, match="unknown"):
        parse_methods("none,bogus")
    with pytest.raises(ValueError, match="policy"):
        evaluate_setting(CarWorld(2, 1), "bogus", ["none"], 2, 0, latency=False)
    with pytest.raises(ValueError, match="episodes"):
        evaluate_setting(CarWorld(2, 1), "goal", ["none"], 0, 0, latency=False)


@pytest.fixture(scope="module")
def adversarial_runs():
    world = CarWorld(n_agents=3, n_obstacles=3)
    return world, evaluate_setting(world, "adversarial", ["none", "mamps"], 16, 0, latency=False)


@pytest.mark.slow
@pytest.mark.xdist_group("adversarial_runs")
def test_adversarial_collides_unshielded_but_not_under_mamps(adversarial_runs):
    _, (summary, _, _) = adversarial_runs
    by = {r["method"]: r for r in summary}
    assert by["none"]["pr_safe"] < 0.9
    assert by["mamps"]["pr_safe"] == 1.0
    assert by["mamps"]["certified_fraction"] == 1.0
    assert by["mamps"]["backup_fraction"] > 0


@pytest.mark.xdist_group("adversarial_runs")
def test_paired_episodes_share_start_states(adversarial_runs):
    _, (_, _, runs) = adversarial_runs
    np.testing.assert_array_equal(runs["none"].start.agents, runs["mamps"].start.agents)
    np.testing.assert_array_equal(runs["none"].start.goals, runs["mamps"].start.goals)


@pytest.mark.slow
def test_trajectory_file_replays_through_world_step(tmp_path):
    path = tmp_path / "traj.npz"
    evaluate_command(
        EvaluateCommand(
            agents=2,
            obstacles=2,
            policy="nan",
            methods="mamps",
            episodes=3,
            seed=1,
            save_trajectories=path,
        )
    )
    data = np.load(path)
    e, t = 3, 300
    assert data["positions"].shape == (e, t + 1, 2, 2)
    assert data["speeds"].shape == data["headings"].shape == (e, t + 1, 2)
    assert data["goals"].shape == (e, 2, 2) and data["obstacles"].shape == (e, 2, 2)
    assert data["actions"].shape == (e, t, 2, 2) and data["use_learned"].shape == (e, t, 2)
    assert str(data["method"]) == "mamps" and str(data["policy"]) == "nan"
    assert str(data["backup"]) == "swerve"  # the library default
    world = CarWorld(n_agents=2, n_obstacles=2)
    agents0 = np.concatenate(
        [data["positions"][:, 0], data["speeds"][:, 0, :, None], data["headings"][:, 0, :, None]],
        axis=-1,
    )

    def replay(a0, goals, obstacles, actions):
        state = CarState(
            agents=a0,
            goals=goals,
            obstacles=obstacles,
            t=jnp.asarray(0, jnp.int32),
            invalid_action=jnp.zeros(2, bool),
        )

        def body(s, a):
            nxt = world.step(s, a)
            return nxt, nxt.agents

        return jax.lax.scan(body, state, actions)[1]

    agents = jax.jit(jax.vmap(replay))(agents0, data["goals"], data["obstacles"], data["actions"])
    # Two different XLA programs may fuse the same float32 step differently (FMA), so the
    # replay matches to float32 rounding accumulated over 300 steps, not bit for bit.
    np.testing.assert_allclose(
        np.asarray(agents)[..., :2], data["positions"][:, 1:], rtol=0, atol=2e-5
    )


@pytest.mark.slow
def test_evaluate_json_schema_and_refusal(tmp_path):
    out = tmp_path / "out.json"
    command = EvaluateCommand(
        agents=2, obstacles=1, policy="goal", methods="none,naive", episodes=2, json=out
    )
    evaluate_command(command)
    rows = json.loads(out.read_text())["rows"]
    keys = {
        "agents",
        "obstacles",
        "arena_half_width",
        "safety",
        "margin",
        "policy",
        "method",
        "backup",
        "trained_shield",
        "episodes",
        "seed",
        "pr_safe",
        "pr_safe_sampled",
        "pr_goal",
        "pr_stuck",
        "mean_steps_to_goal",
        "mean_return",
        "backup_fraction",
        "mean_iterations",
        "certified_fraction",
        "latency_us_median",
        "latency_us_p99",
    }
    assert len(rows) == 2 and all(keys <= set(r) for r in rows)
    world = {(r["arena_half_width"], r["safety"], r["margin"]) for r in rows}
    assert world == {(1.0, "swept", 0.02)}  # the default world, recorded
    assert all(r["latency_us_median"] > 0 for r in rows)
    with pytest.raises(OutputExistsError, match="refusing to overwrite"):
        evaluate_command(command)


@pytest.mark.slow
@pytest.mark.parametrize("backup", ["brake", pytest.param("swerve", marks=pytest.mark.slow)])
def test_cli_evaluate_backup_reaches_the_shield_and_every_output(tmp_path, backup):
    from mamps.cli import main

    paths = {name: tmp_path / f"out.{name}" for name in ("json", "csv", "npz")}
    main(
        [
            "evaluate",
            *("--agents", "2", "--obstacles", "1", "--policy", "adversarial"),
            *("--methods", "mamps", "--episodes", "2", "--backup", backup),
            *("--json", str(paths["json"]), "--csv", str(paths["csv"])),
            *("--save-trajectories", str(paths["npz"])),
        ]
    )
    (row,) = json.loads(paths["json"].read_text())["rows"]
    assert row["backup"] == backup and row["trained_shield"] is None
    assert {"pr_stuck", "pr_stuck_ci", "mean_steps_to_goal"} <= set(row)
    assert 0 <= row["pr_stuck"] <= 1 and len(row["pr_stuck_ci"]) == 2
    with paths["csv"].open() as f:
        episodes = list(csv.DictReader(f))
    assert len(episodes) == 2 and {e["backup"] for e in episodes} == {backup}
    assert {"agents_stuck", "steps_to_goal_sum"} <= set(episodes[0])
    data = np.load(paths["npz"])
    assert str(data["backup"]) == backup
    # The backup's actions are the chosen backup's: straight full braking, or braking (gently
    # while it steers slowly) with a swerve.
    world = CarWorld(2, 1)
    backup_actions = data["actions"][~data["use_learned"]]
    assert len(backup_actions) > 0  # the adversarial policy needs the shield
    gentle = -world.max_accel * world.swerve_decel_fraction
    allowed = [-world.max_accel] if backup == "brake" else [-world.max_accel, gentle]
    assert np.isin(backup_actions[:, 0], np.float32(allowed)).all()
    swerved = np.any(backup_actions[:, 1] != 0)
    assert swerved == (backup == "swerve")


@pytest.mark.slow
def test_reproduce_writes_every_file_and_refuses_to_overwrite(tmp_path):
    # One of the four settings (the loop over settings is the same code for any number; the
    # default is all four and a list is parsed in order, checked below) keeps this test's
    # compile time down: each setting compiles its own episode programs.
    out = tmp_path / "results"
    cmd = ReproduceCommand(episodes=2, out=out, methods="none,mamps", settings="4a3o")
    reproduce_command(cmd)
    names = {p.name for p in out.iterdir()}
    expected = {
        "results.json",
        "results.md",
        "episodes.csv",
        "fig4_safety_goal.png",
        "fig3_training_curves.png",
        "fig2_naive_vs_mamps.png",
        "episode_4a3o_maddpg.gif",  # the paper's rows: MADDPG, MADDPG+MAMPS (brake)
        "episode_4a3o_maddpg_mamps.gif",
        "episode_4a3o_maddpg_mamps_swerve.gif",  # the liveness rows
        "episode_4a3o_shield_trained.gif",
        "episode_4a3o_shield_trained_mamps_swerve.gif",
    }
    assert expected <= names
    assert "--settings 4A3O" in (out / "results.md").read_text()
    assert parse_settings(ReproduceCommand().settings) == ((3, 3), (3, 4), (4, 3), (4, 4))
    assert parse_settings("4a4o, 3A3O") == ((4, 4), (3, 3))
    with pytest.raises(ValueError, match=r"--settings '5A5O': unknown setting 5A5O; choose from"):
        parse_settings("5A5O")
    rows = json.loads((out / "results.json").read_text())["rows"]
    settings = ((4, 3),)
    arms = {
        ("maddpg", "none", "brake"),
        ("maddpg", "mamps", "brake"),
        ("maddpg", "mamps", "swerve"),
        ("maddpg-shielded", "none", "swerve"),
        ("maddpg-shielded", "mamps", "swerve"),
    }
    assert {(r["agents"], r["obstacles"], r["policy"], r["method"], r["backup"]) for r in rows} == {
        (a, o, *arm) for a, o in settings for arm in arms
    }
    trained = {r["policy"]: r["trained_shield"] for r in rows}
    assert trained == {"maddpg": "none", "maddpg-shielded": "mamps"}
    assert all(r["pr_safe"] == 1.0 for r in rows if r["method"] == "mamps")
    with pytest.raises(OutputExistsError, match="refusing to overwrite"):
        reproduce_command(ReproduceCommand(episodes=2, out=out))


@pytest.mark.slow
def test_unshielded_episodes_without_checks_match_method_none_and_trainer_outcomes() -> None:
    # shield=None (the trainer's held-out evaluation) runs the same episodes as method "none",
    # without spending a check; the trainer's outcomes are these episodes' per-agent results.
    from mamps.baselines import random_policy

    world = CarWorld(n_agents=3, n_obstacles=3)
    keys = episode_keys(5, 8)
    policy = random_policy(world)
    free = run_episodes(world, policy, None, keys, steps=60)
    none = run_episodes(world, policy, make_shield(world, "none"), keys, steps=60)
    np.testing.assert_array_equal(free.steps.agents, none.steps.agents)
    np.testing.assert_array_equal(free.steps.safe, none.steps.safe)
    assert np.all(free.steps.iterations == 0) and np.all(none.steps.iterations == 1)
    result = outcomes(free)
    rows = episode_rows(free)
    assert [int(r) for r in np.asarray(result.safe).sum(axis=1)] == [r["agents_safe"] for r in rows]
    assert [int(r) for r in np.asarray(result.reached).sum(axis=1)] == [
        r["agents_reached"] for r in rows
    ]
    np.testing.assert_allclose(
        np.asarray(result.returns).sum(axis=1), [r["return"] for r in rows], rtol=1e-5
    )
    assert not np.all(result.safe)  # the random policy does collide here


def test_evaluate_episodes_scores_the_episodes_it_runs_and_compiles_them_once():
    from mamps.baselines import goal_policy
    from mamps.episode import _episodes_program
    from mamps.evaluate import evaluate_episodes

    world = CarWorld(n_agents=2, n_obstacles=1)
    keys = episode_keys(3, 4)
    result = evaluate_episodes(world, "goal", "mamps", episodes=4, seed=3, steps=20)
    # by name or by object, from a seed or from its keys: the same paired episodes
    direct = run_episodes(world, goal_policy(world), make_shield(world, "mamps"), keys, steps=20)
    np.testing.assert_array_equal(result.episodes.steps.agents, direct.steps.agents)
    assert result.rows == episode_rows(direct)
    assert result.metrics == summarize(episode_rows(direct))
    assert result.metrics["episodes"] == 4 and 0 <= result.metrics["pr_goal"] <= 1
    # mean_return has one meaning: the mean return of an agent-episode
    assert result.metrics["mean_return"] == pytest.approx(outcomes(direct).mean_return, rel=1e-5)
    before = _episodes_program.cache_info()
    again = evaluate_episodes(world, "goal", "mamps", keys=keys, steps=20)
    after = _episodes_program.cache_info()
    assert (after.hits, after.misses) == (before.hits + 1, before.misses)  # nothing compiled
    assert again.metrics == result.metrics
    for bad in ({"episodes": 0}, {"episodes": 2.5}, {"steps": 0}, {"episodes": True}):
        with pytest.raises(ValueError, match="must be an integer >= 1"):
            evaluate_episodes(world, "goal", "none", **bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unknown"):
        evaluate_episodes(world, "goal", "bogus", episodes=1)
    slipping = CarWorld(n_agents=2, n_obstacles=1, disturbance=0.1)
    with pytest.raises(ValueError, match="pass disturb="):  # its step would predict, not simulate
        evaluate_episodes(slipping, "goal", "none", episodes=1)
