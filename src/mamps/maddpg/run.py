"""A MADDPG training run on disk (the folder, loop and files of `mamps.run_folder`).

The run keeps, besides the final actors (policy.eqx), the actors of the evaluation with the
highest held-out Pr(goal) (best_policy.eqx): DDPG-style training is not monotone. A run
trained under a shield is evaluated, and its best policy chosen, under that shield and its
slips.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import equinox as eqx
from jax import Array

from mamps import checkpoint as ckpt
from mamps.baselines import observation_policy
from mamps.cars import CarWorld
from mamps.disturbances import Disturb
from mamps.evaluate import Evaluation, evaluate_episodes
from mamps.maddpg.config import TrainConfig
from mamps.maddpg.networks import act
from mamps.maddpg.train import (
    TrainState,
    init_state,
    make_iteration,
    training_disturbance,
    training_shield,
)
from mamps.run_folder import Limits, Trainer, load_state, train_run

LOG_EVERY = 10_000
"""Environment steps between rows of training metrics."""
MEANS = {"critic_loss": "critic_loss", "actor_loss": "actor_loss", "q_mean": "q_mean"}
"""The training columns of metrics.csv (the iteration's metrics of the same names)."""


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


def trainer(world: CarWorld, cfg: TrainConfig) -> Trainer[TrainState]:
    """The MADDPG trainer of `cfg` in `world`, as the run loop drives it."""
    evaluate = make_evaluator(world, training_shield(world, cfg), training_disturbance(world, cfg))
    return Trainer(
        config=cfg,
        fmt=ckpt.FORMAT,
        config_class=TrainConfig,
        init=lambda: init_state(world, cfg),
        iteration=make_iteration(world, cfg),
        evaluate=lambda state, keys: evaluate(state.nets.actors, keys).metrics,
        policy=lambda state: state.nets.actors,
        means=MEANS,
        log_every=LOG_EVERY,
        checkpoint_every=cfg.checkpoint_every,
        title=f"MADDPG ({cfg.preset}), {world.n_agents} agents, {world.n_obstacles} obstacles",
    )


def load_train_state(path: Path, world: CarWorld, cfg: TrainConfig) -> TrainState:
    """The resumable state in `path`; world and trainer config must match the file's."""
    return load_state(Path(path), trainer(world, cfg), world)


def train(
    world: CarWorld,
    cfg: TrainConfig,
    out: Path,
    resume: bool = False,
    force: bool = False,
    progress: bool = True,
    limits: Limits | None = None,
) -> TrainState:
    """Train MADDPG on `world` with `cfg`, writing the run into `out`; returns the final state.

    `resume=True` continues the run in `out` from its checkpoint (checkpoint.eqx);
    `limits` (wall clock of this call, CPU time across resumes) stop it early, checkpointed
    and resumable.
    """
    return train_run(trainer(world, cfg), world, out, resume, force, progress, limits)
