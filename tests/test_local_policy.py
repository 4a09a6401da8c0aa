"""The local observation, the shared deep-sets actor, the PPO trainer and the `local` policy.

Layers: hand-computed values (a small scene's observation), properties (permutations of the
other cars and of the slots), exact determinism (a resumed run continues bit for bit), and
the shipped policy at N = 3 and N = 64; bad options get a clear error.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mamps
from mamps.cars import CarWorld
from mamps.cars.task import CAR_SLOT, OBSTACLE_SLOT, OWN_FEATURES, local_obs_dim
from mamps.named import make_policy
from mamps.ppo import PPOConfig
from mamps.ppo.networks import ActorCritic, split_local
from mamps.ppo.policy import observing_world, shipped_local_world
from mamps.ppo.run import trainer
from mamps.ppo.train import init_state, make_iteration
from mamps.run_folder import load_state, save_state

K = 3
LOCAL = CarWorld(
    n_agents=6,
    n_obstacles=5,
    arena_half_width=1.5,
    observation="local",
    observed_neighbours=K,
    sensing_radius=1.0,
)


def moving_state(world: CarWorld, seed: int) -> mamps.CarState:
    """A reset state with random speeds, so that relative velocities are not all zero."""
    state = world.reset(jax.random.key(seed))
    speeds = jax.random.uniform(jax.random.key(seed + 1), (world.n_agents,), maxval=2.0)
    return eqx.tree_at(lambda s: s.agents, state, state.agents.at[:, 2].set(speeds))


def test_hand_computed_scene() -> None:
    world = CarWorld(
        n_agents=3, n_obstacles=1, arena_half_width=2.0, observation="local",
        observed_neighbours=2, sensing_radius=1.0,
    )  # fmt: skip
    state = world.make_state(
        [[0, 0, 1, 0], [0.5, 0, 0, math.pi / 2], [0, 3, 0, 0]],
        [[1, 1], [0, 0], [0, 3.5]],
        [[0, -0.5]],
    )
    obs = np.asarray(world.observe(state))
    assert obs.shape == (3, local_obs_dim(2)) == (3, world.obs_dim)
    s2 = math.sqrt(0.5)
    # car 0: speed 1 heading 0; goal at (1, 1); car 1 ahead at 0.5 (at rest: rel. velocity
    # -1 ahead); car 2 is 3 m away (masked); the obstacle 0.5 m to its right.
    want0 = [1, 1, 0, s2, s2, math.sqrt(2), 0.5, 0, -1, 0, 1, 0, 0, 0, 0, 0, 0, -0.5, 1, 0, 0, 0]
    # car 1 faces +y: car 0 lies 0.5 m to its left (rel. velocity 1 m/s to its right, -y
    # in its frame); its goal, at car 0's position, to its left too; the obstacle behind-left.
    want1 = [0, 0, 1, 0, 1, 0.5, 0, 0.5, 0, -1, 1, 0, 0, 0, 0, 0, -0.5, 0.5, 1, 0, 0, 0]
    # car 2 sees nobody within 1 m: every slot empty.
    want2 = [0, 1, 0, 0, 1, 0.5] + [0] * 16
    np.testing.assert_allclose(obs, [want0, want1, want2], atol=1e-6)


@pytest.mark.slow
def test_same_size_at_every_n() -> None:
    for n in (1, 3, 64):
        world = CarWorld(
            n_agents=n, n_obstacles=n, arena_half_width=max(1.0, math.sqrt(n) / 2) + 0.5,
            observation="local", observed_neighbours=K,
        )  # fmt: skip
        obs = world.observe(world.reset(jax.random.key(0)))
        assert world.obs_dim == LOCAL.obs_dim == OWN_FEATURES + K * (CAR_SLOT + OBSTACLE_SLOT)
        assert obs.shape == (n, LOCAL.obs_dim)
        assert bool(jnp.all(jnp.isfinite(obs)))


def test_permutation_equivariant_and_masked() -> None:
    state = moving_state(LOCAL, 3)
    obs = np.asarray(LOCAL.observe(state))
    perm = np.array([4, 2, 0, 5, 1, 3])
    permuted = eqx.tree_at(
        lambda s: (s.agents, s.goals, s.obstacles),
        state,
        (state.agents[perm], state.goals[perm], state.obstacles[::-1]),
    )
    np.testing.assert_array_equal(np.asarray(LOCAL.observe(permuted)), obs[perm])
    # The mask counts exactly the others within the radius, nearest first; empty slots are 0.
    p, z = np.asarray(state.positions), np.asarray(state.obstacles)
    for i in range(LOCAL.n_agents):
        _, cars, obstacles = (np.asarray(a) for a in split_local(jnp.asarray(obs[i])))
        d_cars = np.sort(np.delete(np.linalg.norm(p - p[i], axis=1), i))
        d_obs = np.sort(np.linalg.norm(z - p[i], axis=1))
        for slots, d in ((cars, d_cars), (obstacles, d_obs)):
            inside = min(K, int(np.sum(d <= LOCAL.sensing_radius)))
            np.testing.assert_array_equal(slots[:, -1], [1] * inside + [0] * (K - inside))
            assert np.all(slots[inside:] == 0)
            seen = np.linalg.norm(slots[:inside, :2], axis=1)
            np.testing.assert_allclose(seen, d[:inside], rtol=1e-5, atol=1e-6)


@pytest.mark.slow
def test_actor_is_invariant_to_slot_order() -> None:
    net = ActorCritic(LOCAL, 16, -0.5, jax.random.key(1))
    obs = LOCAL.observe(moving_state(LOCAL, 4))
    own, cars, obstacles = jax.vmap(split_local)(obs)
    shuffled = jnp.concatenate(
        [own, cars[:, ::-1].reshape(len(obs), -1), obstacles[:, [1, 2, 0]].reshape(len(obs), -1)],
        axis=1,
    )
    assert not bool(jnp.all(shuffled == obs))
    np.testing.assert_allclose(net.act(shuffled), net.act(obs), rtol=1e-6, atol=1e-6)
    values = jax.vmap(net.value)
    np.testing.assert_allclose(values(shuffled), values(obs), rtol=1e-6, atol=1e-6)


@pytest.mark.slow
@pytest.mark.xdist_group("ppo_trainer")
def test_trainer_resumes_bit_for_bit(tmp_path) -> None:
    world = CarWorld(
        n_agents=3, n_obstacles=2, arena_half_width=1.0, observation="local",
        observed_neighbours=2, episode_steps=6, backup_policy="planned",
    )  # fmt: skip
    cfg = PPOConfig(
        n_envs=2, rollout_steps=4, minibatches=2, hidden_width=8, epochs=2, clearance_weight=0.1
    )
    iteration = make_iteration(world, cfg)
    state, first = iteration(init_state(world, cfg))
    save_state(tmp_path / "checkpoint.eqx", trainer(world, cfg), world, state)
    straight, metrics = iteration(state)
    resumed, _ = iteration(load_state(tmp_path / "checkpoint.eqx", trainer(world, cfg), world))
    assert int(straight.env_steps) == 16 and int(straight.updates) == 8
    assert int(metrics.finished) >= 2  # the 6-step episodes ended and the worlds reset
    for a, b in zip(jax.tree.leaves(straight), jax.tree.leaves(resumed), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not bool(first.non_finite) and not bool(metrics.non_finite)
    before, after = jax.tree.leaves(state.net), jax.tree.leaves(straight.net)
    assert any(not np.array_equal(a, b) for a, b in zip(before, after, strict=True))
    with pytest.raises(ValueError, match="another trainer config"):
        other = PPOConfig(n_envs=2, rollout_steps=4)
        load_state(tmp_path / "checkpoint.eqx", trainer(world, other), world)
    # A fresh run may start from a file's actor-critic (of the same width), fresh otherwise.
    start = dataclasses.replace(cfg, init_policy=str(tmp_path / "checkpoint.eqx"), seed=1)
    tuned = init_state(world, start)
    for a, b in zip(jax.tree.leaves(tuned.net), jax.tree.leaves(state.net), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert int(tuned.env_steps) == 0 and int(tuned.updates) == 0
    with pytest.raises(ValueError, match="hidden width"):
        init_state(world, dataclasses.replace(start, hidden_width=4))
    with pytest.raises(ValueError, match="robot_radius"):
        init_state(dataclasses.replace(world, robot_radius=0.05), start)
    with pytest.raises(ValueError, match="different setting"):
        wider = dataclasses.replace(world, observed_neighbours=3)
        load_state(tmp_path / "checkpoint.eqx", trainer(wider, cfg), wider)
    # a run started from a file resumes without it (its checkpoint holds the whole state)
    resumable = save_state(tmp_path / "tuned.eqx", trainer(world, start), world, tuned)
    (tmp_path / "checkpoint.eqx").unlink()
    again = load_state(resumable, trainer(world, start), world)
    assert int(again.env_steps) == 0 and int(again.updates) == 0


@pytest.mark.parametrize("n", [3, pytest.param(64, marks=pytest.mark.slow)])
def test_shipped_local_policy_runs_at_any_n(n: int) -> None:
    actor = mamps.load_policy("local")
    world = CarWorld(
        n_agents=n, n_obstacles=n, arena_half_width=max(1.0, math.sqrt(n) / 2),
        backup_policy="planned",
    )  # fmt: skip
    state = world.reset(jax.random.key(n))
    policy = make_policy("local", world)
    actions = policy(state, jax.random.key(0))
    local = observing_world(shipped_local_world(), world)
    assert local.observation == "local" and local.obs_dim == shipped_local_world().obs_dim
    np.testing.assert_array_equal(np.asarray(actions), np.asarray(actor(local.observe(state))))
    assert actions.shape == (n, 2) and bool(jnp.all(jnp.isfinite(actions)))
    assert bool(jnp.all(jnp.abs(actions) <= jnp.asarray([world.max_accel, world.max_steer])))


def test_bad_options_are_refused() -> None:
    for k in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="observed_neighbours"):
            CarWorld(observation="local", observed_neighbours=k)  # type: ignore[arg-type]
    for r in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="sensing_radius"):
            CarWorld(observation="local", sensing_radius=r)
    with pytest.raises(ValueError, match="observation"):
        CarWorld(observation="partial")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="observation='local'"):
        init_state(CarWorld(), PPOConfig())
    with pytest.raises(ValueError, match="minibatches"):
        make_iteration(LOCAL, PPOConfig(n_envs=1, rollout_steps=1, minibatches=4))
    for bad in (
        {"n_envs": 0}, {"lr": -1.0}, {"gamma": 1.5}, {"shield": "exact"},
        {"clearance_weight": -0.1}, {"clearance_radius": 0.0}, {"init_policy": 3},
    ):  # fmt: skip
        with pytest.raises(ValueError):
            PPOConfig(**bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="no setting"):
        mamps.load_policy("local", 3)
    with pytest.raises(ValueError, match="observed_neighbours"):
        observing_world(shipped_local_world(), CarWorld(observation="local", observed_neighbours=7))
    with pytest.raises(ValueError, match="world.observation"):  # a checkpoint records it
        make_policy("maddpg", CarWorld(observation="local"))
    with pytest.raises(ValueError, match="robot_radius"):
        observing_world(shipped_local_world(), CarWorld(robot_radius=0.2, arena_half_width=2.0))


def test_train_command_refuses_bad_local_options(capsys) -> None:
    from mamps.cli import main

    for flag, value in (("--observed-neighbours", "0"), ("--sensing-radius", "-1")):
        args = ["train", "--algorithm", "ppo", "--agents", "3", "--obstacles", "3"]
        with pytest.raises(SystemExit) as exit_info:
            main([*args, flag, value, "--out", "unused"])
        assert exit_info.value.code == 2
        assert flag in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.xdist_group("ppo_trainer")
def test_train_command_runs_and_resumes(tmp_path, capsys) -> None:
    import json

    from mamps.cli import main

    config = tmp_path / "ppo.json"
    small = {"n_envs": 2, "rollout_steps": 4, "minibatches": 2, "hidden_width": 8}
    config.write_text(json.dumps({**small, "total_steps": 8, "eval_episodes": 2}))
    out = tmp_path / "run"
    args = ["train", "--algorithm", "ppo", "--agents", "3", "--obstacles", "2",
            "--episode-steps", "6", "--backup", "planned", "--ppo-config", str(config),
            "--out", str(out), "--no-progress"]  # fmt: skip
    main(args)
    assert {"checkpoint.eqx", "policy.eqx", "best_policy.eqx", "metrics.csv", "curve.png"} <= {
        p.name for p in out.iterdir()
    }
    config.write_text(json.dumps({**small, "total_steps": 16, "eval_episodes": 2}))
    main([*args, "--resume"])
    assert "trained 16 env steps" in capsys.readouterr().out
    main(["evaluate", "--policy", str(out / "policy.eqx"), "--agents", "4", "--obstacles", "1",
          "--episode-steps", "6", "--episodes", "2", "--methods", "mamps"])  # fmt: skip
    assert "mamps" in capsys.readouterr().out  # a PPO file evaluates at any N
    policy = make_policy(str(out), CarWorld(n_agents=5, n_obstacles=1, arena_half_width=1.5))
    assert policy(CarWorld(n_agents=5, n_obstacles=1, arena_half_width=1.5).reset(
        jax.random.key(0)), jax.random.key(0)).shape == (5, 2)  # fmt: skip
    # `mamps evaluate` takes the run folder, in a world of another size, and says what the
    # policy was trained under
    row_file = tmp_path / "rows.json"
    main(["evaluate", "--policy", str(out), "--agents", "5", "--obstacles", "1",
          "--arena-half-width", "1.5", "--methods", "mamps", "--episodes", "2",
          "--episode-steps", "6", "--json", str(row_file)])  # fmt: skip
    (row,) = json.loads(row_file.read_text())["rows"]
    assert (row["agents"], row["obstacles"], row["trained_shield"]) == (5, 1, "mamps")
    assert row["pr_safe"] == 1.0


def test_a_local_policy_file_in_another_setting_runs_in_that_settings_world() -> None:
    # `mamps evaluate --policy FILE --agents 4 --obstacles 4` is the 4A4O world (arena and
    # episode length the default world's, as for --policy local), not the training world's
    # arena at 4 cars; without a size, or at its own size, the file's world as it was
    from mamps.experiments import EvaluateCommand, _evaluation_world
    from mamps.options import WorldFlags
    from mamps.ppo.policy import shipped_local_path

    file = str(shipped_local_path())
    trained = shipped_local_world()
    assert (trained.arena_half_width, trained.episode_steps) != (1.0, 300)
    other = _evaluation_world(EvaluateCommand(policy=file, agents=4, obstacles=4))
    named = _evaluation_world(EvaluateCommand(policy="local", agents=4, obstacles=4))
    for world in (other, named):
        assert (world.n_agents, world.n_obstacles) == (4, 4)
        assert (world.arena_half_width, world.episode_steps) == (1.0, 300)
    assert other.backup_policy == trained.backup_policy  # the rest is the file's
    assert _evaluation_world(EvaluateCommand(policy=file)) == trained
    same = EvaluateCommand(policy=file, agents=trained.n_agents, obstacles=trained.n_obstacles)
    assert _evaluation_world(same) == trained
    flagged = EvaluateCommand(
        policy=file, agents=4, obstacles=4, world=WorldFlags(arena_half_width=1.5, episode_steps=50)
    )
    world = _evaluation_world(flagged)
    assert (world.arena_half_width, world.episode_steps) == (1.5, 50)
