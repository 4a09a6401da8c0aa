"""mamps: provably safe multi-agent RL by multi-agent model predictive shielding, in JAX."""

from mamps import render
from mamps.cars import CarState, CarWorld
from mamps.interop.pettingzoo import pettingzoo_env
from mamps.maddpg.policy import load_policy
from mamps.shield import Shield, ShieldInfo, check_system, is_recoverable
from mamps.system import MultiAgentSystem

__all__ = [
    "CarState",
    "CarWorld",
    "MultiAgentSystem",
    "Shield",
    "ShieldInfo",
    "check_system",
    "is_recoverable",
    "load_policy",
    "pettingzoo_env",
    "render",
]
__version__ = "0.1.0"
