"""Trainer configuration: one frozen dataclass, two presets (`paper`, `default`)."""

from __future__ import annotations

import dataclasses
from typing import Any, Literal, get_args

from mamps.disturbances import DISTURBANCE_MODES, DisturbanceMode
from mamps.fields import (
    is_number,
    nonnegative_numbers,
    one_of,
    positive_numbers,
    require,
    whole_numbers,
)

PresetName = Literal["default", "paper"]
PRESETS: tuple[str, ...] = get_args(PresetName)
TrainShield = Literal["none", "naive", "mamps"]
TRAIN_SHIELDS: tuple[str, ...] = get_args(TrainShield)
"""Shields a run can train under ("none": no shield, no checks): the shield's methods
(`mamps.shield.METHODS`) but "exact", whose 2^N checks are for evaluation."""
LearnFrom = Literal["executed", "proposed"]
LEARN_FROM: tuple[str, ...] = get_args(LearnFrom)
"""Which action a shielded transition stores."""


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Everything the MADDPG trainer needs besides the world. Saved as JSON with every run.

    A shared network is fed in each agent's own order (the agents are interchangeable). Under
    a shield (`shield`), every collected step executes the shielded actions (the world's
    backup replaces the unrecoverable proposals), and a transition stores the action the
    world took ("executed") or the exploration action before the shield ("proposed").
    """

    preset: PresetName = "default"
    """The preset the other fields' defaults come from: "default" (ours) or "paper"."""
    hidden_width: int = 128
    """Units in each hidden layer of the actors and critics."""
    hidden_layers: int = 2
    """Hidden layers of the actors and critics (each followed by a ReLU)."""
    share_networks: bool = False
    """One actor and one critic shared by all agents (N times the data each), not one per agent."""
    actor_lr: float = 1e-3
    """Adam learning rate of the actors."""
    critic_lr: float = 1e-3
    """Adam learning rate of the critics."""
    gamma: float = 0.99
    """Discount factor in the critic target y = r + gamma Q'(x', mu'(o'))."""
    tau: float = 0.01
    """Soft target update rate: theta' <- tau theta + (1 - tau) theta'."""
    batch_size: int = 256
    """Transitions per minibatch of each gradient update."""
    buffer_size: int = 200_000
    """Capacity of the replay buffer in joint transitions (one per world step)."""
    n_envs: int = 16
    """Worlds stepped in parallel (vmapped) during collection."""
    rollout_steps: int = 8
    """Steps each world takes per training iteration (scanned)."""
    updates_per_iter: int = 16
    """Gradient updates (critic, then actor, then targets) per training iteration."""
    noise_std: float = 0.2
    """Std of the Gaussian exploration noise, as a fraction of each action's range."""
    warmup_steps: int = 10_000
    """Environment steps of uniformly random actions before learning starts."""
    total_steps: int = 2_000_000
    """Environment steps (summed over the parallel worlds) to train for."""
    reward_scale: float = 0.1
    """Rewards are multiplied by this before entering the critic targets."""
    eval_every: int = 50_000
    """Environment steps between held-out evaluations of the unshielded policy."""
    eval_episodes: int = 64
    """Held-out episodes per evaluation during training."""
    checkpoint_every: int = 100_000
    """Environment steps between resumable checkpoints."""
    seed: int = 0
    """Seed of the networks, the exploration and the training worlds."""
    shield: TrainShield = "none"
    """Shield on collection and held-out evaluations: "none" (the paper's), "naive", "mamps"."""
    learn_from: LearnFrom = "executed"
    """With a shield, the action a transition stores: "executed" or "proposed" (the policy's)."""
    intervention_weight: float = 0.0
    """With a shield, subtracted from an agent's reward on each step the backup replaced it."""
    disturbance_mode: DisturbanceMode = "random"
    """In a disturbed world (its `disturbance` D > 0, `mamps train --disturbance`), how the
    slips of every collected and held-out step are drawn: "random" (uniform in each car's
    disc of radius D v dt) or "adversarial" (each car pushed the full bound towards its
    nearest robot or obstacle); see `mamps.disturbances`. Unused where D = 0."""

    def __post_init__(self) -> None:
        """Validate every field before anything is compiled."""
        whole_numbers(
            self,
            (
                "hidden_width",
                "hidden_layers",
                "batch_size",
                "buffer_size",
                "n_envs",
                "rollout_steps",
                "updates_per_iter",
                "total_steps",
                "eval_every",
                "eval_episodes",
                "checkpoint_every",
            ),
        )
        whole_numbers(self, ("warmup_steps",), low=0)
        positive_numbers(self, ("actor_lr", "critic_lr", "reward_scale"))
        nonnegative_numbers(self, ("intervention_weight", "noise_std"))
        one_of(self, "preset", PRESETS)
        one_of(self, "shield", TRAIN_SHIELDS)
        one_of(self, "learn_from", LEARN_FROM)
        one_of(self, "disturbance_mode", DISTURBANCE_MODES)
        if self.shield == "none" and (
            self.learn_from != "executed" or self.intervention_weight != 0
        ):
            raise ValueError(
                "learn_from and intervention_weight only apply when training under a shield; "
                "pass shield='naive' or 'mamps' (--shield), or leave them at their defaults."
            )
        require(is_number(self.gamma) and 0 <= self.gamma < 1, "gamma", self.gamma, "in [0, 1)")
        require(is_number(self.tau) and 0 < self.tau <= 1, "tau", self.tau, "in (0, 1]")
        if self.batch_size > self.buffer_size:
            raise ValueError(
                f"batch_size={self.batch_size} exceeds buffer_size="
                f"{self.buffer_size}; use a smaller batch or a larger buffer."
            )
        if self.buffer_size < self.steps_per_iter:
            raise ValueError(
                f"buffer_size={self.buffer_size} is smaller than one iteration's "
                f"{self.steps_per_iter} transitions (n_envs * rollout_steps)."
            )

    @property
    def steps_per_iter(self) -> int:
        """Environment steps collected per training iteration."""
        return self.n_envs * self.rollout_steps

    @property
    def n_iters(self) -> int:
        """Training iterations needed to take at least `total_steps` environment steps."""
        return -(-self.total_steps // self.steps_per_iter)

    def to_json(self) -> dict[str, Any]:
        """The fields as a JSON-ready dict."""
        return dataclasses.asdict(self)


def preset(name: str, n_agents: int, **overrides: Any) -> TrainConfig:
    """The named preset for `n_agents` agents, with any field overridden by keyword.

    `paper` holds the Appendix's values (learning rate 1e-3, gamma 0.95, minibatch 1024,
    8 hidden layers of 128 units for three agents, 10 for four); where the paper is silent
    (tau, noise, buffer, parallel worlds) it shares `default`'s choices. `default` trains
    faster on two CPU cores: one network shared by the agents, small networks, gamma 0.99 (a
    2.5 s horizon at dt 0.025 rather than 0.5 s), minibatch 256.
    """
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}.")
    ok = isinstance(n_agents, int) and not isinstance(n_agents, bool) and n_agents >= 1
    require(ok, "n_agents", n_agents, "an integer >= 1")
    if name == "paper":
        values: dict[str, Any] = dict(
            preset="paper",
            hidden_width=128,
            hidden_layers=8 if n_agents <= 3 else 10,
            actor_lr=1e-3,
            critic_lr=1e-3,
            gamma=0.95,
            batch_size=1024,
        )
    else:
        # One actor and one critic shared by the interchangeable agents: measured on 3A3O
        # (body-frame observations), held-out Pr(goal) 0.84-0.89 after 60-90k env steps with
        # sharing against 0.14-0.30 without.
        values = dict(preset="default", share_networks=True)
    values.update(overrides)
    return TrainConfig(**values)
