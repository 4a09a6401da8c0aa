"""A PPO training run on disk: folder, metrics CSV, timed checkpoints, resume, curve.

Folder layout (`out/`): config.json (world, trainer, code), metrics.csv (one row per
iteration window, with the held-out evaluations), checkpoint.eqx (the resumable state,
rewritten every `checkpoint_minutes` and at the end), policy.eqx (the final actor-critic),
best_policy.eqx (the evaluation with the highest held-out Pr(goal), earliest on ties) and
curve.png. A resumed run continues bit for bit from its checkpoint: the state holds the
worlds, the optimiser and the PRNG key.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

from mamps.baselines import observation_policy
from mamps.cars import CarWorld
from mamps.evaluate import evaluate_episodes
from mamps.maddpg import checkpoint as ckpt
from mamps.maddpg.evaluation import eval_keys
from mamps.maddpg.run import code_version
from mamps.outputs import output_folder
from mamps.ppo.config import PPOConfig
from mamps.ppo.networks import ActorCritic
from mamps.ppo.policy import FORMAT, local_actor, read, save_net
from mamps.ppo.train import Metrics, TrainState, init_state, make_iteration

COLUMNS = (
    "env_steps",
    "updates",
    "wall_s",
    "cpu_s",
    "steps_per_s",
    "policy_loss",
    "value_loss",
    "train_return",
    "train_pr_goal",
    "train_intervention",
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
LOG_EVERY = 50_000
"""Environment steps between rows of training metrics."""


def header(world: CarWorld, cfg: PPOConfig, state: TrainState, kind: str) -> ckpt.Header:
    """The checkpoint header of `state`."""
    return ckpt.Header(
        kind=kind,
        world=dataclasses.asdict(world),
        train=cfg.to_json(),
        env_steps=int(state.env_steps),
        updates=int(state.updates),
    )


def save_state(path: Path, world: CarWorld, cfg: PPOConfig, state: TrainState) -> Path:
    """Write the resumable state."""
    return ckpt.save(path, state, header(world, cfg, state, "train"), fmt=FORMAT)


def load_state(path: Path, world: CarWorld, cfg: PPOConfig) -> TrainState:
    """The resumable state in `path`; the world and trainer config must be the file's."""
    import equinox as eqx

    head, data = read(path)
    if head.kind != "train":
        raise ValueError(f"checkpoint {path} holds a {head.kind}, not a resumable state.")
    ckpt.check_world(path, head, world, may_differ=())
    diff = ckpt.differences("train", PPOConfig(**head.train).to_json(), cfg.to_json())
    diff = [d for d in diff if not d.startswith("train.total_steps")]
    if diff:
        raise ValueError(
            f"checkpoint {path} was written with another trainer config: " + "; ".join(diff)
        )
    return ckpt.load(path, eqx.filter_eval_shape(init_state, world, cfg), head, data)


def evaluate_net(world: CarWorld, net: ActorCritic, shield: str | None, keys: Any) -> Any:
    """`evaluate_episodes` metrics of the deterministic actor on `keys`."""
    policy = observation_policy(world, local_actor(net))
    return evaluate_episodes(world, policy, shield, keys=keys).metrics


class _Window:
    """Sums of the iteration metrics between two CSV rows."""

    def __init__(self) -> None:
        self.finished, self.returns, self.reached = 0, 0.0, 0.0
        self.losses: list[tuple[float, float]] = []
        self.interventions: list[float] = []

    def add(self, m: Metrics) -> None:
        self.finished += int(m.finished)
        self.returns += float(m.return_sum)
        self.reached += float(m.reached_sum)
        self.losses.append((float(m.policy_loss), float(m.value_loss)))
        self.interventions.append(float(m.intervention))

    def summary(self) -> dict[str, float]:
        n = self.finished
        loss = np.mean(self.losses, axis=0) if self.losses else (math.nan, math.nan)
        return {
            "policy_loss": float(loss[0]),
            "value_loss": float(loss[1]),
            "train_return": self.returns / n if n else math.nan,
            "train_pr_goal": self.reached / n if n else math.nan,
            "train_intervention": float(np.mean(self.interventions)),
        }


def _kept_rows(path: Path, until: int | None) -> list[dict[str, str]]:
    if until is None or not path.is_file():
        return []
    with open(path, newline="") as f:
        return [r for r in csv.DictReader(f) if int(float(r["env_steps"])) <= until]


def _cell(column: str, value: float) -> str:
    if not math.isfinite(value):
        return ""
    return str(int(value)) if column in ("env_steps", "updates") else f"{value:.6g}"


def train(
    world: CarWorld,
    cfg: PPOConfig,
    out: Path,
    resume: bool = False,
    force: bool = False,
    progress: bool = True,
    max_seconds: float | None = None,
) -> TrainState:
    """Train the shared local actor with PPO on `world`, writing the run into `out`.

    With `max_seconds` (wall clock of this call) the run stops early, checkpointed and
    resumable (`resume=True` continues it with the same world and config).
    """
    out = Path(out)
    if resume and force:
        raise ValueError("--resume and --force contradict each other; pass one of them.")
    if resume:
        if not (out / CHECKPOINT).is_file():
            raise ValueError(f"cannot resume: {out / CHECKPOINT} does not exist.")
        state = load_state(out / CHECKPOINT, world, cfg)
    else:
        output_folder(out, force, alternative=" or --resume to continue its run")
        state = init_state(world, cfg)
    _write_config(out / CONFIG, world, cfg, resume)
    rows = _kept_rows(out / METRICS, int(state.env_steps) if resume else None)
    best = max((float(r["eval_pr_goal"]) for r in rows if r.get("eval_pr_goal")), default=-1.0)
    wall0 = float(rows[-1]["wall_s"]) if rows else 0.0
    cpu0 = float(rows[-1]["cpu_s"]) if rows else 0.0
    iteration = make_iteration(world, cfg)
    keys = eval_keys(cfg.seed, cfg.eval_episodes)
    shield = None if cfg.shield == "none" else cfg.shield
    steps = int(state.env_steps)
    next_log = (steps // LOG_EVERY + 1) * LOG_EVERY
    next_eval = (steps // cfg.eval_every + 1) * cfg.eval_every
    start, cpu_start, start_steps = time.perf_counter(), time.process_time(), steps
    last_ckpt = start
    window = _Window()
    with open(out / METRICS, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
        while steps < cfg.total_steps:
            state, metrics = iteration(state)
            if bool(metrics.non_finite):
                raise FloatingPointError(
                    f"training diverged: a loss or a weight became non-finite at env step "
                    f"{int(state.env_steps)}; the last good state is {out / CHECKPOINT} (if "
                    "written). Try a smaller learning rate."
                )
            window.add(metrics)
            steps = int(state.env_steps)
            now = time.perf_counter()
            out_of_time = max_seconds is not None and now - start > max_seconds
            last = steps >= cfg.total_steps or out_of_time
            if steps >= next_log or last:
                row: dict[str, float] = {
                    "env_steps": steps,
                    "updates": int(state.updates),
                    "wall_s": wall0 + now - start,
                    "cpu_s": cpu0 + time.process_time() - cpu_start,
                    "steps_per_s": (steps - start_steps) / max(now - start, 1e-9),
                    **window.summary(),
                }
                if steps >= next_eval or last:
                    result = evaluate_net(world, state.net, shield, keys)
                    row.update(
                        eval_pr_goal=result["pr_goal"],
                        eval_pr_safe=result["pr_safe"],
                        eval_return=result["mean_return"],
                        eval_intervention=result["backup_fraction"],
                        eval_pr_stuck=result["pr_stuck"],
                    )
                    if result["pr_goal"] > best:
                        best = result["pr_goal"]
                        save_net(out / BEST, state.net, header(world, cfg, state, "policy"))
                    next_eval = (steps // cfg.eval_every + 1) * cfg.eval_every
                writer.writerow({k: _cell(k, row.get(k, math.nan)) for k in COLUMNS})
                f.flush()
                if progress:
                    print(
                        " ".join(f"{k}={_cell(k, v)}" for k, v in row.items() if _cell(k, v)),
                        flush=True,
                    )
                window, next_log = _Window(), (steps // LOG_EVERY + 1) * LOG_EVERY
            if last or time.perf_counter() - last_ckpt > 60 * cfg.checkpoint_minutes:
                save_state(out / CHECKPOINT, world, cfg, state)
                last_ckpt = time.perf_counter()
            if out_of_time:
                break
    save_net(out / POLICY, state.net, header(world, cfg, state, "policy"))
    _plot(out, world, cfg)
    return jax.block_until_ready(state)


def _write_config(path: Path, world: CarWorld, cfg: PPOConfig, resume: bool) -> None:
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


def _plot(out: Path, world: CarWorld, cfg: PPOConfig) -> None:
    from mamps.maddpg.plot import plot_curve

    under = "no shield" if cfg.shield == "none" else f"{cfg.shield} ({world.backup_policy})"
    plot_curve(
        out / METRICS,
        out / CURVE,
        title=f"PPO, shared local actor, {world.n_agents} agents, {world.n_obstacles} "
        f"obstacles, trained under {under}",
        evaluated=under,
    )
