"""A training run on disk: output folder, progress bar, metrics CSV, checkpoints, curve.

Folder layout (`out/`): config.json (world, trainer and the code that ran it), metrics.csv,
checkpoint.eqx (the resumable state, rewritten on a schedule), policy.eqx (the final actors),
best_policy.eqx (the actors of the evaluation with the highest held-out Pr(goal) so far,
earliest on ties), curve.png, and tensorboard/ when tensorboardX is installed.

DDPG-style training is not monotone (a policy can get worse with more updates), so the run
keeps the best evaluated actors too. The trainer's evaluation episodes come from their own PRNG
stream (see `eval_keys`), separate from any test episodes a user reports on.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import numpy as np
from jax import Array

from mamps.baselines import observation_policy
from mamps.cars import CarWorld
from mamps.disturbances import Disturb
from mamps.evaluate import Evaluation, evaluate_episodes
from mamps.maddpg import checkpoint as ckpt
from mamps.maddpg.config import TrainConfig
from mamps.maddpg.evaluation import eval_keys
from mamps.maddpg.networks import act
from mamps.maddpg.policy import save_policy
from mamps.maddpg.train import (
    TrainState,
    init_state,
    make_iteration,
    training_disturbance,
    training_shield,
)
from mamps.outputs import output_folder

COLUMNS = (
    "env_steps",
    "updates",
    "wall_s",
    "cpu_s",
    "steps_per_s",
    "critic_loss",
    "actor_loss",
    "q_mean",
    "train_return",
    "train_pr_goal",
    "eval_pr_goal",
    "eval_pr_safe",
    "eval_return",
    "eval_intervention",
    "eval_pr_stuck",
)
CHECKPOINT, POLICY, BEST, CONFIG, METRICS, CURVE = (
    "checkpoint.eqx",
    "policy.eqx",
    "best_policy.eqx",
    "config.json",
    "metrics.csv",
    "curve.png",
)
INTEGER_COLUMNS = ("env_steps", "updates")
LOG_EVERY = 10_000
"""Environment steps between rows of training metrics."""


def make_evaluator(
    world: CarWorld, shield: Any = None, disturb: Disturb | None = None
) -> Callable[[eqx.nn.MLP, Array], Evaluation]:
    """`(actors, keys) -> Evaluation` of held-out episodes under `shield` (`evaluate_episodes`).

    `train` passes the run's own shield (`training_shield`) and slips (`disturb`, in a
    disturbed world), so a run trained under a shield is evaluated, and its best policy
    chosen, under that shield and those slips.
    """

    def evaluate(actors: eqx.nn.MLP, keys: Array) -> Evaluation:
        # a pytree of the weights: every evaluation of the run reuses one compiled program
        policy = observation_policy(world, eqx.Partial(act, actors, world))
        return evaluate_episodes(world, policy, shield, keys=keys, disturb=disturb)

    return evaluate


def _prepare_out(out: Path, resume: bool, force: bool) -> None:
    if resume and force:
        raise ValueError("--resume and --force contradict each other; pass one of them.")
    if resume:
        if not (out / CHECKPOINT).is_file():
            raise ValueError(f"cannot resume: {out / CHECKPOINT} does not exist.")
        return
    output_folder(out, force, alternative=" or --resume to continue its run")


def code_version() -> dict[str, Any]:
    """The code a run ran with: mamps, jax and jaxlib versions and the git commit.

    `git_commit` is that of the mamps checkout (None outside one); `git_dirty` says whether
    the package's tracked files had uncommitted changes.

    Bit-for-bit reproduction of a run needs the same code: a change of one ulp in the world's
    step changes every later number of a training run.
    """
    import subprocess

    import jaxlib

    import mamps

    info: dict[str, Any] = {
        "mamps": mamps.__version__,
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "git_commit": None,
        "git_dirty": None,
    }
    src = Path(mamps.__file__).resolve().parent

    def git(*args: str) -> str:
        done = subprocess.run(
            ["git", *args], cwd=src, capture_output=True, text=True, timeout=10, check=True
        )
        return done.stdout.strip()

    try:
        info["git_commit"] = git("rev-parse", "HEAD")
        info["git_dirty"] = bool(git("status", "--porcelain", "--untracked-files=no", "--", "."))
    except (OSError, subprocess.SubprocessError):
        pass
    return info


def _write_config(path: Path, world: CarWorld, cfg: TrainConfig, resume: bool) -> None:
    """config.json; a resumed run keeps the code it started with and lists later code."""
    config: dict[str, Any] = {"world": dataclasses.asdict(world), "train": cfg.to_json()}
    code = code_version()
    old = json.loads(path.read_text()) if resume and path.is_file() else {}
    config["code"] = old.get("code", code)
    later = old.get("resumed_with", [])
    if code != config["code"] and code not in later:
        later = [*later, code]
    if later:
        config["resumed_with"] = later
    path.write_text(json.dumps(config, indent=2) + "\n")


def _header(world: CarWorld, cfg: TrainConfig, state: TrainState, kind: str) -> ckpt.Header:
    return ckpt.Header(
        kind=kind,
        world=dataclasses.asdict(world),
        train=cfg.to_json(),
        env_steps=int(state.env_steps),
        updates=int(state.updates),
    )


def load_train_state(path: Path, world: CarWorld, cfg: TrainConfig) -> TrainState:
    """The resumable state in `path`; world and trainer config must match the file's."""
    header, data = ckpt.read_header(path)
    if header.kind != "train":
        raise ValueError(f"checkpoint {path} holds a {header.kind}, not a resumable state.")
    ckpt.check_world(path, header, world, may_differ=())  # the same world, backup included
    diff = ckpt.differences("train", header.train_config().to_json(), cfg.to_json())
    diff = [d for d in diff if not d.startswith("train.total_steps")]
    if diff:
        raise ValueError(
            f"checkpoint {path} was written with another trainer config: " + "; ".join(diff)
        )
    return ckpt.load(path, eqx.filter_eval_shape(init_state, world, cfg), header, data)


class _Log:
    """Metrics rows to CSV (and TensorBoard if installed)."""

    def __init__(self, out: Path, keep_until: int | None) -> None:
        path = out / METRICS
        rows: list[dict[str, str]] = []
        if keep_until is not None and path.is_file():
            with open(path, newline="") as f:
                rows = [r for r in csv.DictReader(f) if int(float(r["env_steps"])) <= keep_until]
        self.file = open(path, "w", newline="")  # noqa: SIM115 - closed by close()
        self.writer = csv.DictWriter(self.file, fieldnames=COLUMNS)
        self.writer.writeheader()
        self.writer.writerows(rows)
        self.file.flush()
        # The best held-out Pr(goal) of the rows kept: the score of best_policy.eqx so far.
        scores = [float(r["eval_pr_goal"]) for r in rows if r.get("eval_pr_goal")]
        self.best = max(scores, default=-math.inf)
        self.wall_offset = float(rows[-1]["wall_s"]) if rows else 0.0
        self.cpu_offset = float(rows[-1].get("cpu_s") or 0) if rows else 0.0
        self.tb: Any = None
        try:
            from tensorboardX import SummaryWriter  # type: ignore[import-not-found]

            self.tb = SummaryWriter(str(out / "tensorboard"))
        except ImportError:
            pass

    def row(self, values: dict[str, float]) -> None:
        self.writer.writerow({k: _cell(k, values.get(k, math.nan)) for k in COLUMNS})
        self.file.flush()
        if self.tb is not None:
            for k, v in values.items():
                if k != "env_steps" and math.isfinite(v):
                    self.tb.add_scalar(k, v, int(values["env_steps"]))

    def close(self) -> None:
        self.file.close()
        if self.tb is not None:
            self.tb.close()


def _cell(column: str, value: float) -> str:
    """A CSV cell: counters as exact integers, other values to 6 significant digits."""
    if not math.isfinite(value):
        return ""
    return str(int(value)) if column in INTEGER_COLUMNS else f"{value:.6g}"


class _Window:
    """Running sums of the iteration metrics between two CSV rows."""

    def __init__(self) -> None:
        self.losses: list[np.ndarray] = []
        self.finished = 0
        self.return_sum = 0.0
        self.reached_sum = 0.0

    def add(self, m: Any) -> None:
        if np.isfinite(float(m.critic_loss)):
            self.losses.append(np.array([m.critic_loss, m.actor_loss, m.q_mean], np.float64))
        self.finished += int(m.finished)
        self.return_sum += float(m.return_sum)
        self.reached_sum += float(m.reached_sum)

    def summary(self) -> dict[str, float]:
        loss = np.mean(self.losses, axis=0) if self.losses else np.full(3, np.nan)
        n = self.finished
        return {
            "critic_loss": loss[0],
            "actor_loss": loss[1],
            "q_mean": loss[2],
            "train_return": self.return_sum / n if n else math.nan,
            "train_pr_goal": self.reached_sum / n if n else math.nan,
        }


def train(
    world: CarWorld,
    cfg: TrainConfig,
    out: Path,
    resume: bool = False,
    force: bool = False,
    progress: bool = True,
    max_seconds: float | None = None,
    max_cpu_seconds: float | None = None,
) -> TrainState:
    """Train MADDPG on `world` with `cfg`, writing the run into `out`; returns the final state.

    With `max_seconds` (wall clock of this call) or `max_cpu_seconds` (CPU time of the
    process summed over its threads, added up across resumes), training stops early,
    checkpointed and resumable.
    """
    from tqdm import tqdm

    out = Path(out)
    _prepare_out(out, resume, force)
    state = load_train_state(out / CHECKPOINT, world, cfg) if resume else init_state(world, cfg)
    _write_config(out / CONFIG, world, cfg, resume)
    log = _Log(out, keep_until=int(state.env_steps) if resume else None)
    iteration, evaluate = (
        make_iteration(world, cfg),
        make_evaluator(world, training_shield(world, cfg), training_disturbance(world, cfg)),
    )
    keys = eval_keys(cfg.seed, cfg.eval_episodes)
    steps = int(state.env_steps)
    next_log, next_eval, next_ckpt = (
        _next(steps, every) for every in (LOG_EVERY, cfg.eval_every, cfg.checkpoint_every)
    )
    window, start, start_steps = _Window(), time.perf_counter(), steps
    cpu_start = time.process_time()
    bar = tqdm(
        total=cfg.total_steps,
        initial=min(steps, cfg.total_steps),
        unit="step",
        disable=not progress,
        dynamic_ncols=True,
    )
    postfix: dict[str, str] = {}
    try:
        while steps < cfg.total_steps:
            state, metrics = iteration(state)
            if bool(metrics.non_finite):
                raise FloatingPointError(
                    f"training diverged: a loss or a network weight became non-finite at "
                    f"env step {int(state.env_steps)}; the last good state is "
                    f"{out / CHECKPOINT} (if written). Try a smaller learning rate."
                )
            window.add(metrics)
            steps = int(state.env_steps)
            bar.update(cfg.steps_per_iter)
            cpu = log.cpu_offset + time.process_time() - cpu_start
            out_of_time = (
                max_seconds is not None and time.perf_counter() - start > max_seconds
            ) or (max_cpu_seconds is not None and cpu > max_cpu_seconds)
            last = steps >= cfg.total_steps or out_of_time
            if steps >= next_log or steps >= next_eval or last:
                elapsed = time.perf_counter() - start
                row = {
                    "env_steps": steps,
                    "updates": int(state.updates),
                    "wall_s": log.wall_offset + elapsed,
                    "cpu_s": cpu,
                    "steps_per_s": (steps - start_steps) / max(elapsed, 1e-9),
                    **window.summary(),
                }
                if steps >= next_eval or last:
                    result = evaluate(state.nets.actors, keys).metrics
                    row.update(
                        eval_pr_goal=result["pr_goal"],
                        eval_pr_safe=result["pr_safe"],
                        eval_return=result["mean_return"],
                        eval_intervention=result["backup_fraction"],
                        eval_pr_stuck=result["pr_stuck"],
                    )
                    goal, safe = result["pr_goal"], result["pr_safe"]
                    postfix.update(goal=f"{goal:.2f}", safe=f"{safe:.2f}")
                    if float(goal) > log.best:
                        log.best = float(goal)
                        save_policy(
                            out / BEST, state.nets.actors, _header(world, cfg, state, "policy")
                        )
                    next_eval = _next(steps, cfg.eval_every)
                log.row(row)
                postfix.update(sps=f"{row['steps_per_s']:.0f}", ret=f"{row['train_return']:.1f}")
                bar.set_postfix(postfix)
                window, next_log = _Window(), _next(steps, LOG_EVERY)
            if steps >= next_ckpt or last:
                ckpt.save(out / CHECKPOINT, state, _header(world, cfg, state, "train"))
                next_ckpt = _next(steps, cfg.checkpoint_every)
            if out_of_time:
                break
    finally:
        bar.close()
        log.close()
    save_policy(out / POLICY, state.nets.actors, _header(world, cfg, state, "policy"))
    from mamps.maddpg.plot import plot_curve

    under = "no shield" if cfg.shield == "none" else f"{cfg.shield} ({world.backup_name})"
    plot_curve(
        out / METRICS,
        out / CURVE,
        title=f"MADDPG ({cfg.preset}), {world.n_agents} agents, {world.n_obstacles} obstacles, "
        f"trained under {under}",
        evaluated=under,
    )
    return state


def _next(steps: int, every: int) -> int:
    return (steps // every + 1) * every
