"""A training run on disk, for every trainer: the folder, the loop, metrics, checkpoints, curve.

Folder layout (`out/`): config.json (world, trainer and the code that ran it), metrics.csv,
checkpoint.eqx (the resumable state, rewritten on the trainer's schedule and at the end),
policy.eqx (the final policy), best_policy.eqx (the policy of the evaluation with the highest
held-out Pr(goal) so far, earliest on ties), curve.png, and tensorboard/ when tensorboardX is
installed.

Training is not monotone (a policy can get worse with more updates), so the run keeps the
best evaluated policy too. The held-out episodes come from their own PRNG stream (`eval_keys`),
separate from any test episodes a user reports on. A resumed run continues from its
checkpoint with the same world and trainer config (`total_steps` may grow).

Each trainer (`mamps.maddpg.run`, `mamps.ppo.run`) describes itself as a `Trainer`, and
`train_run` does the rest.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Generic, TypeVar

import equinox as eqx
import jax
from jax import Array

from mamps import checkpoint as ckpt
from mamps.cars import CarWorld
from mamps.outputs import output_folder

CHECKPOINT, POLICY, BEST, CONFIG, METRICS, CURVE = (
    "checkpoint.eqx",
    "policy.eqx",
    "best_policy.eqx",
    "config.json",
    "metrics.csv",
    "curve.png",
)
RUN_COLUMNS = ("env_steps", "updates", "wall_s", "cpu_s", "steps_per_s")
"""The first columns of every metrics.csv: progress and time."""
EPISODE_COLUMNS = ("train_return", "train_pr_goal")
"""Means over the training episodes that ended since the last row."""
EVAL_COLUMNS = {
    "eval_pr_goal": "pr_goal",
    "eval_pr_safe": "pr_safe",
    "eval_return": "mean_return",
    "eval_intervention": "backup_fraction",
    "eval_pr_stuck": "pr_stuck",
}
"""The held-out evaluation's columns: column -> `mamps.evaluate_episodes` metric."""
INTEGER_COLUMNS = ("env_steps", "updates")
EVAL_STREAM = 1
"""The PRNG stream of the held-out episodes (a trainer draws its own from other streams)."""

S = TypeVar("S")


@dataclasses.dataclass(frozen=True)
class Trainer(Generic[S]):
    """What a trainer gives the run loop; `S` is its resumable state (`env_steps`, `updates`).

    An iteration returns `(state, metrics)`, the metrics holding `finished`, `return_sum` and
    `reached_sum` (the episodes that ended), `non_finite`, and the fields `means` names.
    """

    config: Any
    """The trainer's frozen config: `total_steps`, `eval_every`, `eval_episodes`, `seed`,
    `shield` and `to_json()` (saved in config.json and every checkpoint)."""
    fmt: str
    """The checkpoint format name (`mamps.checkpoint.read_header(fmt=...)`)."""
    config_class: Callable[..., Any]
    """The config's class: `config_class(**header.train)` is a checkpoint's config."""
    init: Callable[[], S]
    """A fresh state."""
    iteration: Callable[[S], tuple[S, Any]]
    """One compiled training iteration."""
    evaluate: Callable[[S, Array], Mapping[str, Any]]
    """`mamps.evaluate_episodes` metrics of the state's policy on held-out episode keys."""
    policy: Callable[[S], Any]
    """The part of the state a policy file holds."""
    means: Mapping[str, str]
    """Training columns of metrics.csv: column -> metrics field, averaged between rows over
    the iterations where it is finite."""
    log_every: int
    """Environment steps between rows of training metrics."""
    checkpoint_every: int | None = None
    """Environment steps between resumable checkpoints (None: by time only)."""
    checkpoint_seconds: float | None = None
    """Seconds between resumable checkpoints (None: by steps only)."""
    title: str = ""
    """The curve's title."""
    template: Callable[[], S] | None = None
    """A state of the resumable structure, for loading a checkpoint (None: `init`; a
    trainer whose `init` reads files passes one that does not)."""

    @property
    def columns(self) -> tuple[str, ...]:
        """The columns of metrics.csv."""
        return (*RUN_COLUMNS, *self.means, *EPISODE_COLUMNS, *EVAL_COLUMNS)


@dataclasses.dataclass(frozen=True)
class Limits:
    """When a run stops early (checkpointed and resumable); None: no limit."""

    seconds: float | None = None
    """Wall-clock seconds of this call."""
    cpu_seconds: float | None = None
    """CPU seconds of the process (summed over its threads), added up across resumes."""

    def __post_init__(self) -> None:
        for name in ("seconds", "cpu_seconds"):
            value = getattr(self, name)
            if value is not None and not (isinstance(value, int | float) and value > 0):
                raise ValueError(f"{name}={value!r} is invalid: it must be a number > 0.")


def eval_keys(seed: int, episodes: int) -> Array:
    """Held-out episode keys: a stream that training never draws from."""
    return jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), EVAL_STREAM), episodes)


def prepare_out(out: Path, resume: bool, force: bool) -> None:
    """Check `out` for a resume, or make it an empty folder (an occupied one needs `force`)."""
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


def write_config(path: Path, world: CarWorld, train: dict[str, Any], resume: bool) -> None:
    """config.json; a resumed run keeps the code it started with and lists later code."""
    config: dict[str, Any] = {"world": dataclasses.asdict(world), "train": train}
    code = code_version()
    old = json.loads(path.read_text()) if resume and path.is_file() else {}
    config["code"] = old.get("code", code)
    later = old.get("resumed_with", [])
    if code != config["code"] and code not in later:
        later = [*later, code]
    if later:
        config["resumed_with"] = later
    path.write_text(json.dumps(config, indent=2) + "\n")


def header(world: CarWorld, config: Any, state: Any, kind: str) -> ckpt.Header:
    """The checkpoint header of `state` (`kind`: "train" or "policy")."""
    return ckpt.Header(
        kind=kind,
        world=dataclasses.asdict(world),
        train=config.to_json(),
        env_steps=int(state.env_steps),
        updates=int(state.updates),
    )


def save_state(path: Path, trainer: Trainer[S], world: CarWorld, state: S) -> Path:
    """Write the resumable state."""
    return ckpt.save(path, state, header(world, trainer.config, state, "train"), fmt=trainer.fmt)


def save_policy(path: Path, trainer: Trainer[S], world: CarWorld, state: S) -> Path:
    """Write the state's policy alone, as a `policy` checkpoint."""
    head = header(world, trainer.config, state, "policy")
    return ckpt.save(path, trainer.policy(state), head, fmt=trainer.fmt)


def load_state(path: Path, trainer: Trainer[S], world: CarWorld) -> S:
    """The resumable state in `path`; the world and trainer config must be the file's."""
    head, data = ckpt.read_header(path, fmt=trainer.fmt, train_class=trainer.config_class)
    if head.kind != "train":
        raise ValueError(f"checkpoint {path} holds a {head.kind}, not a resumable state.")
    ckpt.check_world(path, head, world, may_differ=())  # the same world, backup included
    stored = trainer.config_class(**head.train).to_json()
    diff = ckpt.differences("train", stored, trainer.config.to_json())
    diff = [d for d in diff if not d.startswith("train.total_steps")]
    if diff:
        raise ValueError(
            f"checkpoint {path} was written with another trainer config: " + "; ".join(diff)
        )
    return ckpt.load(path, eqx.filter_eval_shape(trainer.template or trainer.init), head, data)


def cell(column: str, value: float) -> str:
    """A CSV cell: counters as exact integers, other values to 6 significant digits."""
    if not math.isfinite(value):
        return ""
    return str(int(value)) if column in INTEGER_COLUMNS else f"{value:.6g}"


class _Log:
    """Metrics rows to CSV (and TensorBoard if installed), the rows before a resume kept."""

    def __init__(self, out: Path, columns: tuple[str, ...], keep_until: int | None) -> None:
        path = out / METRICS
        rows: list[dict[str, str]] = []
        if keep_until is not None and path.is_file():
            with open(path, newline="") as f:
                rows = [r for r in csv.DictReader(f) if int(float(r["env_steps"])) <= keep_until]
        self.columns = columns
        self.file = open(path, "w", newline="")  # noqa: SIM115 - closed by close()
        self.writer = csv.DictWriter(self.file, fieldnames=columns, extrasaction="ignore")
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
        self.writer.writerow({k: cell(k, values.get(k, math.nan)) for k in self.columns})
        self.file.flush()
        if self.tb is not None:
            for k, v in values.items():
                if k != "env_steps" and math.isfinite(v):
                    self.tb.add_scalar(k, v, int(values["env_steps"]))

    def close(self) -> None:
        self.file.close()
        if self.tb is not None:
            self.tb.close()


class _Window:
    """Running sums of the iteration metrics between two CSV rows."""

    def __init__(self, means: Mapping[str, str]) -> None:
        self.means = means
        self.sums = dict.fromkeys(means, 0.0)
        self.counts = dict.fromkeys(means, 0)
        self.finished = 0
        self.return_sum = 0.0
        self.reached_sum = 0.0

    def add(self, metrics: Any) -> None:
        for column, name in self.means.items():
            value = float(getattr(metrics, name))
            if math.isfinite(value):  # (e.g. no update yet: no loss)
                self.sums[column] += value
                self.counts[column] += 1
        self.finished += int(metrics.finished)
        self.return_sum += float(metrics.return_sum)
        self.reached_sum += float(metrics.reached_sum)

    def summary(self) -> dict[str, float]:
        n = self.finished
        return {
            **{
                c: self.sums[c] / self.counts[c] if self.counts[c] else math.nan for c in self.means
            },
            "train_return": self.return_sum / n if n else math.nan,
            "train_pr_goal": self.reached_sum / n if n else math.nan,
        }


def train_run(
    trainer: Trainer[S],
    world: CarWorld,
    out: Path,
    resume: bool = False,
    force: bool = False,
    progress: bool = True,
    limits: Limits | None = None,
) -> S:
    """Train with `trainer` in `world`, writing the run into `out`; returns the final state.

    `resume=True` continues the run in `out` from its checkpoint; `limits` stop it early,
    checkpointed and resumable.
    """
    from tqdm import tqdm

    out, cfg, limits = Path(out), trainer.config, limits or Limits()
    prepare_out(out, resume, force)
    state = load_state(out / CHECKPOINT, trainer, world) if resume else trainer.init()
    write_config(out / CONFIG, world, cfg.to_json(), resume)
    log = _Log(out, trainer.columns, keep_until=int(state.env_steps) if resume else None)  # type: ignore[attr-defined]
    keys = eval_keys(cfg.seed, cfg.eval_episodes)
    steps = int(state.env_steps)  # type: ignore[attr-defined]
    next_log, next_eval = _next(steps, trainer.log_every), _next(steps, cfg.eval_every)
    next_ckpt = _next(steps, trainer.checkpoint_every) if trainer.checkpoint_every else None
    window, start, start_steps = _Window(trainer.means), time.perf_counter(), steps
    cpu_start, last_ckpt = time.process_time(), start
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
            state, metrics = trainer.iteration(state)
            if bool(metrics.non_finite):
                raise FloatingPointError(
                    f"training diverged: a loss or a network weight became non-finite at "
                    f"env step {int(state.env_steps)}; the last good state is "  # type: ignore[attr-defined]
                    f"{out / CHECKPOINT} (if written). Try a smaller learning rate."
                )
            window.add(metrics)
            bar.update(int(state.env_steps) - steps)  # type: ignore[attr-defined]
            steps = int(state.env_steps)  # type: ignore[attr-defined]
            now = time.perf_counter()
            cpu = log.cpu_offset + time.process_time() - cpu_start
            out_of_time = (limits.seconds is not None and now - start > limits.seconds) or (
                limits.cpu_seconds is not None and cpu > limits.cpu_seconds
            )
            last = steps >= cfg.total_steps or out_of_time
            if steps >= next_log or steps >= next_eval or last:
                row = {
                    "env_steps": steps,
                    "updates": int(state.updates),  # type: ignore[attr-defined]
                    "wall_s": log.wall_offset + now - start,
                    "cpu_s": cpu,
                    "steps_per_s": (steps - start_steps) / max(now - start, 1e-9),
                    **window.summary(),
                }
                if steps >= next_eval or last:
                    result = trainer.evaluate(state, keys)
                    row.update({c: float(result[m]) for c, m in EVAL_COLUMNS.items()})
                    goal = row["eval_pr_goal"]
                    postfix.update(goal=f"{goal:.2f}", safe=f"{row['eval_pr_safe']:.2f}")
                    if goal > log.best:
                        log.best = goal
                        save_policy(out / BEST, trainer, world, state)
                    next_eval = _next(steps, cfg.eval_every)
                log.row(row)
                postfix.update(sps=f"{row['steps_per_s']:.0f}", ret=f"{row['train_return']:.1f}")
                bar.set_postfix(postfix)
                window, next_log = _Window(trainer.means), _next(steps, trainer.log_every)
            due = (next_ckpt is not None and steps >= next_ckpt) or (
                trainer.checkpoint_seconds is not None
                and time.perf_counter() - last_ckpt > trainer.checkpoint_seconds
            )
            if due or last:
                save_state(out / CHECKPOINT, trainer, world, state)
                last_ckpt = time.perf_counter()
                if trainer.checkpoint_every:
                    next_ckpt = _next(steps, trainer.checkpoint_every)
            if out_of_time:
                break
    finally:
        bar.close()
        log.close()
    save_policy(out / POLICY, trainer, world, state)
    from mamps.maddpg.plot import plot_curve

    under = "no shield" if cfg.shield == "none" else f"{cfg.shield} ({world.backup_name})"
    title = f"{trainer.title}, trained under {under}"
    plot_curve(out / METRICS, out / CURVE, title=title, evaluated=under)
    return jax.block_until_ready(state)


def _next(steps: int, every: int) -> int:
    return (steps // every + 1) * every
