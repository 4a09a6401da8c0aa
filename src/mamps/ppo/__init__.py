"""A shared local actor trained by PPO with parameter sharing (IPPO), under a shield.

One set of weights acts for every car from its local observation (`CarWorld(observation=
"local")`), so a policy trained with 8 cars runs in a world of any size. The cars of all
the vmapped worlds are one batch of PPO samples. See docs/local_policy.md.
"""

from mamps.ppo.config import PPOConfig

__all__ = ["PPOConfig"]
