"""mamps: provably safe multi-agent RL by multi-agent model predictive shielding, in JAX.

`import mamps` loads the world and the shield only; the trainer, the renderer and the
environment adapters (`load_policy`, `render`, `pettingzoo_env`, `jaxmarl_env`) load on
first use.

It also sets two of JAX's CPU defaults for small programs with loops, such as a batch-1
shield decision (measured in docs/shield.md), both read when JAX's CPU backend starts, so
they apply when `mamps` is imported before the first computation:

- CPU async dispatch off: handing each small call to a worker thread costs tens of
  microseconds. `MAMPS_ASYNC_DISPATCH=1` before the import keeps JAX's default (or
  `jax.config.update("jax_cpu_enable_async_dispatch", True)` after it, before the first
  computation).
- XLA's small-while-loop threshold raised from 1 KiB to SMALL_LOOP_BYTES: XLA compiles a
  while loop whose one iteration touches fewer bytes into one function instead of running
  its body kernel by kernel, which makes the shield's backup rollouts at N <= 16 about 1.2x
  faster; big loops (training, batched evaluation) are not touched. `MAMPS_SMALL_LOOP_BYTES`
  before the import sets another threshold, `MAMPS_SMALL_LOOP_BYTES=0` keeps XLA's. It is
  appended to `XLA_FLAGS`, and left alone where `XLA_FLAGS` already sets
  `--xla_backend_extra_options`. XLA then compiles those loops differently, and float32
  results can differ in the last bit from XLA's threshold (an episode then diverges from
  where they first differ): a seed reproduces an episode bit for bit under one setting.
"""

from __future__ import annotations

import importlib
import os
from typing import TYPE_CHECKING, Any

SMALL_LOOP_BYTES = 65536
"""XLA's small-while-loop threshold (bytes per iteration) that `import mamps` sets."""


def _cpu_defaults() -> None:
    """Synchronous CPU dispatch and small loops in one function, unless the user chose."""
    bytes_ = os.environ.get("MAMPS_SMALL_LOOP_BYTES", "").strip() or str(SMALL_LOOP_BYTES)
    if not bytes_.isdigit():
        raise ValueError(
            f"MAMPS_SMALL_LOOP_BYTES={bytes_!r} is invalid: it must be a whole number of "
            "bytes (0 keeps XLA's threshold)."
        )
    flags = os.environ.get("XLA_FLAGS", "")
    if int(bytes_) > 0 and "xla_backend_extra_options" not in flags:
        option = f"--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold={bytes_}"
        os.environ["XLA_FLAGS"] = f"{flags} {option}".strip()  # read when XLA first compiles
    if os.environ.get("MAMPS_ASYNC_DISPATCH", "") not in ("", "0"):
        return
    import jax

    jax.config.update("jax_cpu_enable_async_dispatch", False)  # read when the backend starts


_cpu_defaults()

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
