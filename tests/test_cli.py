"""The `mamps` command as a user meets it: one-line errors, every config field a flag, the
world's flags and their records, outputs never overwritten, and a light `import mamps`."""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import pytest

import mamps
from mamps import checkpoint as ckpt
from mamps.cars import CarWorld
from mamps.cli import main, parse
from mamps.maddpg.command import TrainCommand
from mamps.maddpg.config import TrainConfig, preset
from mamps.maddpg.networks import init_actors
from mamps.options import flag_message
from mamps.outputs import OutputExistsError, output_files, output_folder

TINY_WORLD = CarWorld(n_agents=2, n_obstacles=1, arena_half_width=1.2, margin=0.03)
TINY_TRAINER = [
    *("--hidden-width", "8", "--hidden-layers", "1", "--batch-size", "4", "--buffer-size", "64"),
    *("--n-envs", "2", "--rollout-steps", "4", "--updates-per-iter", "2", "--warmup-steps", "0"),
    *("--eval-episodes", "2"),
]
"""`mamps train` flags of a trainer small enough to compile and run in seconds."""


def refused(capsys, args: list[str], status: int = 2) -> str:
    """The message of a command that fails: one line on stderr, no traceback."""
    capsys.readouterr()
    with pytest.raises(SystemExit) as exited:
        main(args)
    assert exited.value.code == status
    err = capsys.readouterr().err
    assert err.startswith("mamps: error: ") and err.count("\n") == 1, err
    return err.removeprefix("mamps: error: ").strip()


@pytest.fixture(scope="module")
def policy_file(tmp_path_factory):
    """An untrained policy checkpoint for TINY_WORLD (written without training)."""
    path = tmp_path_factory.mktemp("policy") / "policy.eqx"
    cfg = TrainConfig(hidden_width=8, hidden_layers=1)
    actors = init_actors(jax.random.PRNGKey(0), TINY_WORLD, cfg)
    header = ckpt.Header("policy", dataclasses.asdict(TINY_WORLD), cfg.to_json(), 0, 0)
    return ckpt.save(path, actors, header)


# ----------------------------------------------------------------------------- errors

EVALUATE = ["evaluate", "--episodes", "2"]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ([*EVALUATE, "--agents", "0", "--policy", "goal"], "--agents 0 is invalid"),
        ([*EVALUATE, "--obstacles", "-1", "--policy", "goal"], "--obstacles -1 is invalid"),
        ([*EVALUATE, "--policy", "nosuch"], "--policy 'nosuch' is unknown; choose one of"),
        ([*EVALUATE, "--methods", "mamps,foo"], "unknown method foo; choose from none, naive"),
        (["evaluate", "--episodes", "0"], "--episodes 0 is invalid: it must be an integer >= 1"),
        ([*EVALUATE, "--horizon", "0", "--policy", "goal"], "--horizon 0 is invalid"),
        ([*EVALUATE, "--margin", "-1", "--policy", "goal"], "--margin -1.0 is invalid"),
        ([*EVALUATE, "--arena-half-width", "0", "--policy", "goal"], "--arena-half-width 0.0"),
        (
            [*EVALUATE, "--agents", "8", "--obstacles", "4", "--policy", "goal"],
            "--arena-half-width 1.0 is too small to place 8 agents, their goals and 4 obstacles "
            "without overlap; use --arena-half-width >= 1.055.",
        ),
        (
            [*EVALUATE, "--agents", "13", "--obstacles", "0", "--arena-half-width", "3"]
            + ["--policy", "goal", "--methods", "exact"],
            "supports N <= 12; this system has N=13. Use --methods 'mamps'.",
        ),
        (
            [*EVALUATE, "--policy", "maddpg", "--arena-half-width", "2"],
            "--arena-half-width 2.0 contradicts",
        ),
        ([*EVALUATE, "--policy", "maddpg", "--agents", "5"], "no shipped policy for 5 agents"),
        (
            ["train", "--agents", "9", "--obstacles", "9", "--out", "never-written"],
            "use --arena-half-width >= 1.270",
        ),
        (["train", "--agents", "1", "--obstacles", "0", "--out", "x", "--steps", "0"], "--steps 0"),
        (
            ["train", "--agents", "1", "--obstacles", "0", "--out", "x", "--batch-size", "99"]
            + ["--buffer-size", "98"],
            "--batch-size 99 exceeds --buffer-size 98",
        ),
        (
            [
                "train",
                "--agents",
                "1",
                "--obstacles",
                "0",
                "--out",
                "x",
                "--learn-from",
                "proposed",
            ],
            "only apply when training under a shield",
        ),
        (
            ["train", "--agents", "1", "--obstacles", "0", "--out", "x", "--max-minutes", "0"],
            "--max-minutes 0.0 is invalid",
        ),
    ],
)
def test_a_refused_input_is_one_line_and_status_2(capsys, tmp_path, monkeypatch, args, message):
    monkeypatch.chdir(tmp_path)  # nothing is written, wherever it would go
    assert message in refused(capsys, args)
    assert not any(tmp_path.iterdir())


@pytest.mark.slow
def test_a_corrupted_checkpoint_is_refused_in_one_line(capsys, tmp_path, policy_file):
    broken = tmp_path / "broken.eqx"
    data = policy_file.read_bytes()
    broken.write_bytes(data[:-8] + bytes(8))
    assert "is corrupted" in refused(capsys, [*EVALUATE, "--policy", str(broken)])
    broken.write_bytes(b"not a checkpoint\n")
    assert "header is unreadable" in refused(capsys, [*EVALUATE, "--policy", str(broken)])


def test_outputs_are_never_overwritten_without_force(capsys, tmp_path):
    report = tmp_path / "rows.json"
    report.write_text("{}")
    message = refused(capsys, [*EVALUATE, "--policy", "goal", "--json", str(report)])
    assert (
        message == f"refusing to overwrite {report}: it already exists; pass --force to replace it."
    )
    folder = tmp_path / "taken"
    folder.mkdir()
    (folder / "notes.txt").write_text("mine")
    for command in (["reproduce", "--out"], ["demo", "--out"]):
        assert "refusing to overwrite" in refused(
            capsys, [*command, str(folder), "--episodes", "2"]
        )
    train = ["train", "--agents", "1", "--obstacles", "0", "--out", str(folder)]
    assert "pass --force to replace it or --resume to continue its run" in refused(capsys, train)
    assert (folder / "notes.txt").read_text() == "mine"


def test_a_failure_that_is_not_the_input_exits_1_and_debug_shows_the_traceback(capsys, monkeypatch):
    from mamps import experiments

    def diverge(*args, **kwargs):
        raise FloatingPointError("the episodes diverged")

    monkeypatch.setattr(experiments, "evaluate_setting", diverge)
    message = refused(capsys, [*EVALUATE, "--policy", "goal"], status=1)
    assert message.startswith("FloatingPointError: the episodes diverged") and "--debug" in message
    with pytest.raises(FloatingPointError):
        main([*EVALUATE, "--policy", "goal", "--debug"])
    monkeypatch.setenv("MAMPS_DEBUG", "1")
    with pytest.raises(ValueError, match="--episodes 0 is invalid"):
        main(["evaluate", "--episodes", "0"])


def test_flag_message_rewords_field_names_only():
    flags = {"arena_half_width": "--arena-half-width", "n_agents": "--agents"}
    message = "arena_half_width=1.0 is too small; use arena_half_width >= 2.0 (world.n_agents: 3)"
    assert flag_message(message, flags) == (
        "--arena-half-width 1.0 is too small; use --arena-half-width >= 2.0 (world.n_agents: 3)"
    )


def test_output_folder_and_files(tmp_path, monkeypatch):
    run = tmp_path / "run"
    assert output_folder(run) == run and run.is_dir()
    (run / "old.csv").write_text("x")
    with pytest.raises(OutputExistsError, match="refusing to overwrite"):
        output_folder(run)
    output_folder(run, force=True)
    assert run.is_dir() and not any(run.iterdir())
    (run / "old.csv").write_text("x")
    monkeypatch.chdir(run)
    with pytest.raises(OutputExistsError, match="holds the current directory"):
        output_folder(tmp_path, force=True)
    nested = tmp_path / "a" / "b.json"
    assert output_files([None, nested]) == [nested] and nested.parent.is_dir()
    nested.write_text("{}")
    with pytest.raises(OutputExistsError, match="already exists"):
        output_files([nested])
    assert output_files([nested], force=True) == [nested]


# ----------------------------------------------------------------------------- flags


def test_every_trainer_field_is_a_flag_with_the_preset_as_default(capsys):
    with pytest.raises(SystemExit) as exited:
        main(["train", "--help"])
    assert exited.value.code == 0
    help_text = capsys.readouterr().out
    for field in dataclasses.fields(TrainConfig):
        assert "--" + field.name.replace("_", "-") in help_text, field.name
    for flag in ("--agents", "--arena-half-width", "--safety", "--margin", "--backup", "--steps"):
        assert flag in help_text
    base = ["train", "--agents", "4", "--obstacles", "4", "--out", "runs/x"]
    # The README's reproducible command gives the preset's config, field for field.
    cmd = parse([*base, "--steps", "1550080", "--eval-episodes", "128"])
    assert isinstance(cmd, TrainCommand)
    assert cmd.trainer.config() == preset("default", 4, total_steps=1550080, eval_episodes=128)
    paper = parse([*base, "--preset", "paper", "--gamma", "0.9", "--no-share-networks"])
    assert paper.trainer.config() == preset("paper", 4, gamma=0.9)
    assert paper.trainer.config().hidden_layers == 10  # the paper's depth for four agents
    assert parse([*base, "--total-steps", "64"]).trainer.config().total_steps == 64


@pytest.mark.slow
def test_evaluate_flags_reach_the_world_and_every_record(tmp_path):
    paths = {name: tmp_path / f"out.{name}" for name in ("json", "csv")}
    main(
        [
            "evaluate",
            *("--agents", "8", "--obstacles", "4", "--arena-half-width", "1.5"),
            *("--safety", "sampled", "--margin", "0.03", "--backup", "brake"),
            *("--policy", "goal", "--methods", "mamps", "--episodes", "2"),
            *("--json", str(paths["json"]), "--csv", str(paths["csv"])),
        ]
    )
    (row,) = json.loads(paths["json"].read_text())["rows"]
    want = {"agents": 8, "obstacles": 4, "arena_half_width": 1.5, "safety": "sampled"}
    want |= {"margin": 0.03, "backup": "brake"}
    assert {k: row[k] for k in want} == want
    assert row["pr_safe"] == 1.0 and row["certified_fraction"] == 1.0
    with paths["csv"].open() as f:
        episodes = list(csv.DictReader(f))
    assert len(episodes) == 2
    assert {(e["arena_half_width"], e["safety"], e["margin"]) for e in episodes} == {
        ("1.5", "sampled", "0.03")
    }


def test_a_thousand_cars_fit_the_arena_the_flags_give():
    from mamps.experiments import EvaluateCommand, _evaluation_world
    from mamps.options import WorldFlags

    cmd = EvaluateCommand(
        agents=1024, obstacles=1024, world=WorldFlags(arena_half_width=16), policy="goal"
    )
    world = _evaluation_world(cmd)  # checked, nothing run
    assert (world.n_agents, world.n_obstacles, world.arena_half_width) == (1024, 1024, 16)


def test_the_demo_replaces_only_its_own_folder(tmp_path, monkeypatch):
    from mamps import experiments
    from mamps.demo import MARKER, DemoCommand, demo

    forced = []

    def reproduce(cmd):
        forced.append(cmd.force)
        return output_folder(cmd.out, cmd.force)

    monkeypatch.setattr(experiments, "reproduce_command", reproduce)
    out = tmp_path / "demo"
    demo(DemoCommand(out=out))
    assert (out / MARKER).is_file()
    demo(DemoCommand(out=out))  # its own folder: replaced without --force
    assert forced == [False, True]


@pytest.mark.slow
def test_a_checkpoint_keeps_its_world_but_its_safety_flags(capsys, tmp_path, policy_file):
    report = tmp_path / "rows.json"
    args = [*EVALUATE, "--policy", str(policy_file), "--methods", "none", "--json", str(report)]
    main([*args, "--safety", "sampled", "--margin", "0.05"])
    (row,) = json.loads(report.read_text())["rows"]
    assert (row["agents"], row["obstacles"], row["arena_half_width"]) == (2, 1, 1.2)
    assert (row["safety"], row["margin"]) == ("sampled", 0.05)
    message = refused(capsys, [*args, "--force", "--arena-half-width", "2"])
    assert message == f"--arena-half-width 2.0 contradicts {policy_file}, trained with 1.2."


@pytest.mark.slow
def test_train_flags_are_recorded_in_the_run_and_its_checkpoints(tmp_path, capsys):
    from mamps.maddpg.run import make_evaluator
    from mamps.maddpg.train import training_disturbance, training_shield

    out = tmp_path / "run"
    args = ["train", "--agents", "2", "--obstacles", "1", "--arena-half-width", "1.2"]
    args += [
        "--safety",
        "sampled",
        "--margin",
        "0.03",
        "--out",
        str(out),
        "--no-progress",
        *TINY_TRAINER,
    ]
    main([*args, "--backup", "brake", "--episode-steps", "6", "--steps", "16"])  # 8 per world
    world = dataclasses.replace(
        TINY_WORLD, safety="sampled", backup_policy="brake", episode_steps=6
    )
    config = json.loads((out / "config.json").read_text())
    assert config["world"] == dataclasses.asdict(world)
    assert config["train"]["hidden_width"] == 8 and config["train"]["total_steps"] == 16
    for name in ("checkpoint.eqx", "policy.eqx", "best_policy.eqx"):
        header, _ = ckpt.read_header(out / name)
        assert header.world_config() == world and header.train == config["train"]
    with (out / "metrics.csv").open() as f:
        (metrics,) = csv.DictReader(f)
    assert metrics["train_return"] != ""  # each world finished a 6-step episode
    # the held-out evaluation's episodes are as long (the run's program, compiled once)
    cfg = ckpt.read_header(out / "policy.eqx")[0].train_config()
    actors = init_actors(jax.random.PRNGKey(1), world, cfg)
    evaluate = make_evaluator(world, training_shield(world, cfg), training_disturbance(world, cfg))
    evaluation = evaluate(actors, jax.random.split(jax.random.key(0), 2))
    assert {r["steps"] for r in evaluation.rows} == {6}
    # A resumed run continues in the same world: the backup, the margin and the length.
    same = ["--backup", "brake", "--episode-steps", "6"]
    message = refused(capsys, [*args, "--episode-steps", "6", "--steps", "32", "--resume"])
    assert "world.backup_policy: file has 'brake', expected 'auto'" in message
    message = refused(capsys, [*args, *same, "--margin", "0.04", "--resume"])
    assert "world.margin: file has 0.03, expected 0.04" in message
    message = refused(capsys, [*args, "--backup", "brake", "--steps", "32", "--resume"])
    assert "world.episode_steps: file has 6, expected 300" in message


@pytest.mark.slow
def test_train_in_a_disturbed_world_under_the_robust_shield(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["train", "--agents", "2", "--obstacles", "1", "--out", str(out), "--no-progress"]
    args += [*TINY_TRAINER, "--backup", "committed", "--shield", "mamps", "--eval-every", "8"]
    # refusals name their flags, before anything is compiled
    assert refused(capsys, [*args, "--disturbance", "-0.1"]).startswith("--disturbance -0.1 ")
    with pytest.raises(SystemExit) as exited:  # tyro's own refusal of a choice
        main([*args, "--disturbance-mode", "wild"])
    assert exited.value.code == 2
    assert "invalid choice 'wild' for argument '--disturbance-mode'" in capsys.readouterr().err
    assert not out.exists()
    slips = ["--disturbance", "0.05", "--disturbance-mode", "adversarial"]
    main([*args, *slips, "--steps", "16"])
    config = json.loads((out / "config.json").read_text())
    assert config["world"]["disturbance"] == 0.05
    assert config["train"]["disturbance_mode"] == "adversarial"
    header, _ = ckpt.read_header(out / "policy.eqx")
    assert header.world_config().disturbance == 0.05
    with open(out / "metrics.csv", newline="") as f:
        evaluated = [r for r in csv.DictReader(f) if r["eval_pr_goal"]]
    assert evaluated and all(float(r["eval_pr_safe"]) == 1.0 for r in evaluated)
    # resuming keeps the bound and the slips' mode
    message = refused(capsys, [*args, "--steps", "32", "--resume"])
    assert "world.disturbance: file has 0.05, expected 0.0" in message
    message = refused(capsys, [*args, "--disturbance", "0.05", "--steps", "32", "--resume"])
    assert "train.disturbance_mode: file has 'adversarial', expected 'random'" in message
    main([*args, *slips, "--steps", "32", "--resume"])
    assert json.loads((out / "config.json").read_text())["train"]["total_steps"] == 32


# ----------------------------------------------------------------------------- import


def _python(code: str, env: dict[str, str]) -> list[str]:
    """The lines a fresh interpreter prints for `code` (its last error line if it fails)."""
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=False
    )
    return done.stdout.splitlines() or done.stderr.strip().splitlines()[-1:]


def _environment(**extra: str) -> dict[str, str]:
    unset = ("XLA_FLAGS", "MAMPS_SMALL_LOOP_BYTES", "MAMPS_ASYNC_DISPATCH")
    return {**{k: v for k, v in os.environ.items() if k not in unset}, **extra}


@pytest.mark.slow
def test_import_mamps_is_light_and_changes_no_jax_setting():
    code = (
        "import os, sys, jax\n"
        "before = (dict(jax.config.values), os.environ.get('XLA_FLAGS'))\n"
        "import mamps\n"
        "print((dict(jax.config.values), os.environ.get('XLA_FLAGS')) == before)\n"
        "heavy = ['optax', 'matplotlib', 'PIL', 'tyro', 'mamps.maddpg', 'mamps.render']\n"
        "print([m for m in heavy if m in sys.modules])\n"
        "assert callable(mamps.load_policy) and callable(mamps.pettingzoo_env)\n"
        "assert mamps.render.episode_gif and 'jaxmarl_env' in dir(mamps)\n"
        "print(sorted(m for m in ('optax', 'mamps.maddpg') if m in sys.modules))\n"
    )
    expected = ["True", "[]", "['mamps.maddpg', 'optax']"]
    assert _python(code, _environment()) == expected
    assert _python(code, _environment(XLA_FLAGS="--xla_cpu_enable_fast_math=false")) == expected


def test_configure_cpu_settings_from_arguments_and_environment():
    from mamps import SMALL_LOOP_BYTES, cpu_settings

    option = "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold="
    ours = f"{option}{SMALL_LOOP_BYTES}"
    assert cpu_settings(None, None, {}) == (ours, False)
    assert cpu_settings(None, None, {"MAMPS_SMALL_LOOP_BYTES": "4096"}) == (f"{option}4096", False)
    assert cpu_settings(None, None, {"MAMPS_SMALL_LOOP_BYTES": "0"}) == ("", False)
    assert cpu_settings(None, None, {"MAMPS_ASYNC_DISPATCH": "1"}) == (ours, True)
    assert cpu_settings(0, True, {"MAMPS_SMALL_LOOP_BYTES": "4096"}) == ("", True)
    mine = "--xla_cpu_enable_fast_math=false"
    assert cpu_settings(None, None, {"XLA_FLAGS": mine}) == (f"{mine} {ours}", False)
    theirs = "--xla_backend_extra_options=xla_cpu_disable_loop_unrolling"
    assert cpu_settings(None, None, {"XLA_FLAGS": theirs}) == (theirs, False)
    with pytest.raises(ValueError, match="MAMPS_SMALL_LOOP_BYTES='lots' is invalid"):
        cpu_settings(None, None, {"MAMPS_SMALL_LOOP_BYTES": "lots"})
    with pytest.raises(ValueError, match="small_loop_bytes=-1 must be >= 0"):
        cpu_settings(-1, None, {})
    with pytest.raises(ValueError, match="must be an int"):
        cpu_settings(True, None, {})  # type: ignore[arg-type]


@pytest.mark.slow
def test_configure_cpu_sets_both_before_the_first_computation_and_refuses_after():
    code = (
        "import os, jax, mamps\n"
        "mamps.configure_cpu()\n"
        "dispatch = jax.config.values['jax_cpu_enable_async_dispatch']\n"
        "print(repr(os.environ.get('XLA_FLAGS')), dispatch)\n"
        "jax.numpy.ones(2).block_until_ready()\n"
        "mamps.configure_cpu()  # the same settings again: nothing to do\n"
        "try:\n"
        "    mamps.configure_cpu(async_dispatch=True)\n"
        "except RuntimeError as e:\n"
        "    print(e)\n"
    )
    from mamps import SMALL_LOOP_BYTES

    ours = f"--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold={SMALL_LOOP_BYTES}"
    assert _python(code, _environment()) == [
        f"{ours!r} False",
        "mamps.configure_cpu() must be called before JAX's first computation: JAX's CPU "
        "backend has already started, and it reads these settings when it starts.",
    ]


@pytest.mark.slow
def test_the_small_loop_threshold_puts_the_shield_loops_in_one_function():
    # This process ran mamps.configure_cpu() before its first computation (tests/conftest.py).
    world = mamps.CarWorld(n_agents=4, n_obstacles=4)
    state = world.reset(jax.random.key(0))
    text = jax.jit(mamps.Shield(world)).lower(state, jnp.zeros((4, 2))).compile().as_text()
    if os.environ.get("MAMPS_SMALL_LOOP_BYTES", "") != "0":
        assert text.count('xla_cpu_small_call="true"') >= 3  # search, rollout, stride
