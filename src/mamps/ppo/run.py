"""A PPO training run on disk (the folder, loop and files of `mamps.run_folder`).

The checkpoint (rewritten every `checkpoint_minutes` and at the end) holds the worlds, the
optimiser and the PRNG key, so a resumed run continues bit for bit. policy.eqx and
best_policy.eqx hold the actor-critic (`mamps.ppo.policy.load_net`).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from jax import Array

from mamps.baselines import observation_policy
from mamps.cars import CarWorld
from mamps.evaluate import evaluate_episodes
from mamps.ppo.config import PPOConfig
from mamps.ppo.policy import FORMAT, local_actor
from mamps.ppo.train import TrainState, init_state, make_iteration
from mamps.run_folder import Limits, Trainer, train_run

LOG_EVERY = 50_000
"""Environment steps between rows of training metrics."""
MEANS = {
    "policy_loss": "policy_loss",
    "value_loss": "value_loss",
    "train_intervention": "intervention",
}
"""The training columns of metrics.csv: column -> the iteration's metric."""


def trainer(world: CarWorld, cfg: PPOConfig) -> Trainer[TrainState]:
    """The PPO trainer of `cfg` in `world`, as the run loop drives it."""
    shield = None if cfg.shield == "none" else cfg.shield

    def evaluate(state: TrainState, keys: Array) -> dict[str, Any]:
        policy = observation_policy(world, local_actor(state.net))
        return evaluate_episodes(world, policy, shield, keys=keys).metrics

    return Trainer(
        config=cfg,
        fmt=FORMAT,
        config_class=PPOConfig,
        init=lambda: init_state(world, cfg),
        iteration=make_iteration(world, cfg),
        evaluate=evaluate,
        policy=lambda state: state.net,
        means=MEANS,
        log_every=LOG_EVERY,
        checkpoint_seconds=60 * cfg.checkpoint_minutes,
        title=f"PPO, shared local actor, {world.n_agents} agents, {world.n_obstacles} obstacles",
        template=lambda: init_state(world, dataclasses.replace(cfg, init_policy=None)),
    )


def train(
    world: CarWorld,
    cfg: PPOConfig,
    out: Path,
    resume: bool = False,
    force: bool = False,
    progress: bool = True,
    limits: Limits | None = None,
) -> TrainState:
    """Train the shared local actor with PPO on `world`, writing the run into `out`.

    `resume=True` continues the run in `out` with the same world and config; `limits` stop
    it early, checkpointed and resumable.
    """
    return train_run(trainer(world, cfg), world, out, resume, force, progress, limits)
