"""The PPO trainer's configuration: one frozen dataclass, saved with every run."""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Literal, get_args

from mamps.fields import (
    is_number,
    nonnegative_numbers,
    one_of,
    positive_numbers,
    require,
    whole_numbers,
)

PPOShield = Literal["none", "naive", "mamps"]
PPO_SHIELDS: tuple[str, ...] = get_args(PPOShield)
"""Shields a run can collect under ("none": the proposals are executed as they are)."""


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """Everything the PPO trainer needs besides the world (which must observe "local").

    Every car of every world is one sample of one shared actor-critic. Under a shield the
    world executes the shield's actions; the learner learns from its own proposal (its
    log-probability) and the reward of the executed step, less `intervention_weight` on
    each step the backup replaced the proposal.
    """

    seed: int = 0
    """Seed of the networks, the action sampling and the training worlds."""
    n_envs: int = 64
    """Worlds stepped in parallel (vmapped) during collection."""
    rollout_steps: int = 32
    """Steps each world takes per iteration (scanned) before the PPO update."""
    epochs: int = 2
    """Passes over each iteration's samples."""
    minibatches: int = 4
    """Minibatches per pass (the samples are the cars of all worlds and steps)."""
    lr: float = 1e-3
    """Adam learning rate (actor and critic, one optimiser)."""
    max_grad_norm: float = 0.5
    """Gradients are clipped to this global norm."""
    gamma: float = 0.99
    """Discount factor."""
    gae_lambda: float = 0.95
    """lambda of generalised advantage estimation."""
    clip_eps: float = 0.2
    """epsilon of the clipped surrogate objective."""
    vf_coef: float = 0.5
    """Weight of the value loss."""
    ent_coef: float = 0.0
    """Weight of the entropy bonus."""
    hidden_width: int = 32
    """Units of each hidden layer (the per-neighbour encoders and the heads)."""
    log_std_init: float = -0.5
    """Initial log standard deviation of the Gaussian actions (in units of the limits)."""
    reward_scale: float = 0.1
    """The world's rewards are multiplied by this."""
    shield: PPOShield = "mamps"
    """Shield on collection and on the held-out evaluations."""
    intervention_weight: float = 0.05
    """With a shield, subtracted (after scaling) from a car's reward on each step the backup
    replaced its proposal."""
    progress_weight: float = 10.0
    """Weight w of the potential-based shaping term w (d_t - gamma d_{t+1}) added to a car's
    (scaled) reward, d its distance to its goal (Ng et al. 1999: it leaves the optimal
    policies unchanged; it turns each step's progress into reward at once)."""
    reach_bonus: float = 1.0
    """Added (after scaling) to a car's reward on the step it first reaches its goal in an
    episode."""
    clearance_weight: float = 0.0
    """Weight w of the clearance term, w max(0, 1 - d / clearance_radius) subtracted from a
    car's (scaled) reward each step, d the distance from its centre to the nearest other
    car's or obstacle's centre after the step (0: no such term)."""
    clearance_radius: float = 0.5
    """The distance (m) below which the clearance term is paid."""
    total_steps: int = 1_500_000
    """Environment steps (one world's step, all its cars; summed over the worlds)."""
    eval_every: int = 250_000
    """Environment steps between held-out evaluations."""
    eval_episodes: int = 32
    """Held-out episodes per evaluation."""
    checkpoint_minutes: float = 2.0
    """Wall-clock minutes between resumable checkpoints (and one at the end)."""
    init_policy: str | None = None
    """A PPO policy or checkpoint file whose actor-critic a fresh run starts from (None:
    fresh weights); its hidden width must be `hidden_width`. The optimiser starts fresh."""

    def __post_init__(self) -> None:
        """Validate every field before anything is compiled."""
        whole_numbers(
            self,
            (
                "n_envs",
                "rollout_steps",
                "epochs",
                "minibatches",
                "hidden_width",
                "total_steps",
                "eval_every",
                "eval_episodes",
            ),
        )
        seed_ok = isinstance(self.seed, int) and not isinstance(self.seed, bool)
        require(seed_ok, "seed", self.seed, "an integer")
        positive = ("lr", "max_grad_norm", "clip_eps", "reward_scale", "checkpoint_minutes")
        positive_numbers(self, (*positive, "clearance_radius"))
        nonnegative = ("vf_coef", "ent_coef", "intervention_weight", "progress_weight")
        nonnegative_numbers(self, (*nonnegative, "reach_bonus", "clearance_weight"))
        for name in ("gamma", "gae_lambda"):
            value = getattr(self, name)
            require(is_number(value) and 0 <= value <= 1, name, value, "in [0, 1]")
        finite = is_number(self.log_std_init) and math.isfinite(self.log_std_init)
        require(finite, "log_std_init", self.log_std_init, "a finite number")
        path_ok = self.init_policy is None or isinstance(self.init_policy, str)
        require(path_ok, "init_policy", self.init_policy, "a file path or None")
        one_of(self, "shield", PPO_SHIELDS)

    @property
    def steps_per_iter(self) -> int:
        """Environment steps per iteration (n_envs x rollout_steps)."""
        return self.n_envs * self.rollout_steps

    def to_json(self) -> dict[str, Any]:
        """The fields as a JSON-ready dict."""
        return dataclasses.asdict(self)
