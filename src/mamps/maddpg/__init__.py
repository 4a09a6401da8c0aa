"""MADDPG (decentralised actors, centralised critics) for the car world, in JAX."""

from mamps.maddpg.config import TrainConfig, preset
from mamps.maddpg.policy import load_policy, load_policy_file
from mamps.maddpg.run import train

__all__ = [
    "TrainConfig",
    "load_policy",
    "load_policy_file",
    "preset",
    "train",
]
