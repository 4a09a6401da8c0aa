"""mamps: provably safe multi-agent RL by multi-agent model predictive shielding, in JAX.

`import mamps` loads the world and the shield only; the trainer, the renderer and the
environment adapters (`load_policy`, `render`, `pettingzoo_env`, `jaxmarl_env`) load on
first use.

It also turns off JAX's CPU async dispatch, which costs tens of microseconds on every call of
a small program with a loop, such as a batch-1 shield decision (measured in docs/shield.md).
JAX reads the setting when its CPU backend starts, so it applies when `mamps` is imported
before the first computation. To keep JAX's default, set `MAMPS_ASYNC_DISPATCH=1` before the
import, or `jax.config.update("jax_cpu_enable_async_dispatch", True)` after it and before
the first computation.
"""

from __future__ import annotations

import importlib
import os
from typing import TYPE_CHECKING, Any


def _synchronous_cpu_dispatch() -> None:
    """Run CPU computations on the calling thread unless the user chose otherwise."""
    if os.environ.get("MAMPS_ASYNC_DISPATCH", "") not in ("", "0"):
        return
    import jax

    jax.config.update("jax_cpu_enable_async_dispatch", False)  # read when the backend starts


_synchronous_cpu_dispatch()

from mamps.cars import CarState, CarWorld  # noqa: E402
from mamps.shield import Shield, ShieldInfo, check_system, is_recoverable  # noqa: E402
from mamps.system import MultiAgentSystem  # noqa: E402

if TYPE_CHECKING:
    from mamps import render
    from mamps.interop.jaxmarl import jaxmarl_env
    from mamps.interop.pettingzoo import pettingzoo_env
    from mamps.maddpg.policy import load_policy

_LAZY: dict[str, tuple[str, str | None]] = {
    "jaxmarl_env": ("mamps.interop.jaxmarl", "jaxmarl_env"),
    "load_policy": ("mamps.maddpg.policy", "load_policy"),
    "pettingzoo_env": ("mamps.interop.pettingzoo", "pettingzoo_env"),
    "render": ("mamps.render", None),
}
"""Public names loaded on first use: name -> (module, attribute; None: the module)."""


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module 'mamps' has no attribute {name!r}")
    module, attribute = _LAZY[name]
    value = importlib.import_module(module)
    if attribute is not None:
        value = getattr(value, attribute)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})


__all__ = [
    "CarState",
    "CarWorld",
    "MultiAgentSystem",
    "Shield",
    "ShieldInfo",
    "check_system",
    "is_recoverable",
    "jaxmarl_env",
    "load_policy",
    "pettingzoo_env",
    "render",
]
__version__ = "0.1.0"
