"""Adapters from the car world to other libraries' APIs (optional extras).

`pettingzoo_env` (PettingZoo's `ParallelEnv`, numpy dicts) and `jaxmarl_env` (JaxMARL's
`MultiAgentEnv`, jit- and vmap-able); each imports its library only when an env is made.
"""

from mamps.interop.jaxmarl import jaxmarl_env
from mamps.interop.pettingzoo import pettingzoo_env

__all__ = ["jaxmarl_env", "pettingzoo_env"]
