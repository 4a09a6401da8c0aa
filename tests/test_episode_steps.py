"""`--episode-steps`: the one episode length of `mamps evaluate` and `mamps train`.

The flag sets the world's `episode_steps`, which the episodes run, every evaluation row and
output file records, and every training run and checkpoint keeps (a training run's:
tests/test_cli.py, in the run that checks every recorded flag); a resumed run refuses
another length, and a checkpoint without the field counts as the world's default (300).
"""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path
from typing import Any

import jax
import numpy as np
import pytest

from mamps import checkpoint as ckpt
from mamps.cars import CarWorld
from mamps.cli import main
from mamps.experiments import EvaluateCommand, _evaluation_world
from mamps.maddpg.config import TrainConfig
from mamps.maddpg.networks import init_actors
from mamps.maddpg.policy import load_policy_file
from mamps.named import make_policy
from mamps.options import WorldFlags

WORLD = CarWorld(n_agents=2, n_obstacles=1, arena_half_width=1.2)
TRAINER = [
    *("--hidden-width", "8", "--hidden-layers", "1", "--batch-size", "4", "--buffer-size", "64"),
    *("--n-envs", "2", "--rollout-steps", "4", "--updates-per-iter", "2", "--warmup-steps", "0"),
    *("--eval-episodes", "2", "--no-progress"),
]
"""`mamps train` flags of a trainer small enough to compile and run in seconds."""


def refused(capsys, args: list[str]) -> str:
    """The message of a refused command: one line on stderr, status 2."""
    capsys.readouterr()
    with pytest.raises(SystemExit) as exited:
        main(args)
    assert exited.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("mamps: error: ") and err.count("\n") == 1, err
    return err.removeprefix("mamps: error: ").strip()


def policy_checkpoint(path: Path, world_fields: dict[str, Any]) -> Path:
    """An untrained policy checkpoint for WORLD whose header holds `world_fields`."""
    cfg = TrainConfig(hidden_width=8, hidden_layers=1)
    actors = init_actors(jax.random.PRNGKey(0), WORLD, cfg)
    return ckpt.save(path, actors, ckpt.Header("policy", world_fields, cfg.to_json(), 0, 0))


@pytest.mark.parametrize("value", ["0", "-3"])
@pytest.mark.parametrize(
    "command",
    [
        ["evaluate", "--episodes", "2", "--policy", "goal"],
        ["train", "--agents", "2", "--obstacles", "1", "--out", "run"],
    ],
)
def test_a_length_below_one_is_refused_in_one_line(capsys, tmp_path, monkeypatch, command, value):
    monkeypatch.chdir(tmp_path)
    message = refused(capsys, [*command, "--episode-steps", value])
    assert message == f"--episode-steps {value} is invalid: it must be an integer >= 1."
    assert not any(tmp_path.iterdir())  # refused before anything is written


def test_the_flag_sets_the_world_of_every_policy_and_is_never_a_policy_mismatch(tmp_path):
    def world(policy: str, steps: int | None = None) -> CarWorld:
        flags = WorldFlags(episode_steps=steps)
        return _evaluation_world(EvaluateCommand(policy=policy, world=flags))

    assert world("goal").episode_steps == CarWorld.episode_steps == 300
    assert world("goal", 40).episode_steps == 40
    assert world("maddpg-shielded", 900).episode_steps == 900
    # a policy never reads the episode length: the shipped one runs in longer episodes
    make_policy("maddpg", world("maddpg", 900))
    # a checkpoint's own length is the default; the flag replaces it
    fields = dataclasses.asdict(WORLD) | {"episode_steps": 50}
    trained = policy_checkpoint(tmp_path / "p.eqx", fields)
    assert world(str(trained)).episode_steps == 50
    longer = world(str(trained), 120)
    assert longer == dataclasses.replace(WORLD, episode_steps=120)
    load_policy_file(trained, longer)


def test_a_checkpoint_without_the_field_counts_as_300(tmp_path):
    fields = dataclasses.asdict(WORLD)
    del fields["episode_steps"]
    old = policy_checkpoint(tmp_path / "old.eqx", fields)
    header, _ = ckpt.read_header(old)
    assert "episode_steps" not in header.world and header.world_config() == WORLD
    assert _evaluation_world(EvaluateCommand(policy=str(old))).episode_steps == 300
    load_policy_file(old, WORLD)
    # the check a resumed run makes: the same world, the episode length included
    ckpt.check_world(old, header, WORLD, may_differ=())
    with pytest.raises(ValueError, match="world.episode_steps: file has 300, expected 40"):
        ckpt.check_world(old, header, dataclasses.replace(WORLD, episode_steps=40), may_differ=())


@pytest.mark.slow
def test_evaluate_runs_and_records_the_length_in_every_output(tmp_path):
    out = {name: tmp_path / f"out.{name}" for name in ("json", "csv", "npz")}
    main(
        [
            "evaluate",
            *("--agents", "2", "--obstacles", "1", "--policy", "goal", "--methods", "none"),
            *("--episodes", "2", "--episode-steps", "25"),
            *("--json", str(out["json"]), "--csv", str(out["csv"])),
            *("--save-trajectories", str(out["npz"])),
        ]
    )
    (row,) = json.loads(out["json"].read_text())["rows"]
    assert row["episode_steps"] == 25
    with out["csv"].open() as f:
        episodes = list(csv.DictReader(f))
    assert [(e["episode_steps"], e["steps"]) for e in episodes] == [("25", "25")] * 2
    with np.load(out["npz"]) as run:
        assert int(run["episode_steps"]) == 25
        assert run["positions"].shape == (2, 26, 2, 2)  # the start, then 25 steps
