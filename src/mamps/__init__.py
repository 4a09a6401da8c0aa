"""mamps: provably safe multi-agent RL by multi-agent model predictive shielding, in JAX.

`import mamps` loads the world and the shield only, and changes nothing in the process's
JAX or XLA settings. The evaluation, the trainer, the renderer and the environment adapters
(`evaluate_episodes`, `observation_policy`, `load_policy`, `render`, `pettingzoo_env`,
`jaxmarl_env`) load on first use.

`configure_cpu()` is the one opt-in setting for small programs with loops, such as a
batch-1 shield decision in a control loop; the `mamps` command and the benchmarks call it.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from mamps.cars import CarState, CarWorld
from mamps.checker import check_system
from mamps.rest import brake_to_rest, rest_steps
from mamps.shield import Shield, ShieldInfo, is_recoverable
from mamps.system import MultiAgentSystem

SMALL_LOOP_BYTES = 65536
"""The small-while-loop threshold (bytes per iteration) that `configure_cpu` sets by default."""

SMALL_LOOP_ENV = "MAMPS_SMALL_LOOP_BYTES"
"""Overrides `configure_cpu`'s default threshold (0: keep XLA's), for the `mamps` command."""

ASYNC_DISPATCH_ENV = "MAMPS_ASYNC_DISPATCH"
"""Set to 1 to keep JAX's asynchronous CPU dispatch under `configure_cpu`'s defaults."""

_SMALL_LOOP_OPTION = "xla_cpu_small_while_loop_byte_threshold"


def configure_cpu(
    *, small_loop_bytes: int | None = None, async_dispatch: bool | None = None
) -> None:
    """Set JAX's CPU defaults for small programs with loops; call before JAX first computes.

    Two settings, both read when JAX's CPU backend starts:

    - `async_dispatch=False` turns CPU async dispatch off: handing each small call to a
      worker thread costs tens of microseconds, more than a batch-1 decision's own work.
    - `small_loop_bytes` raises XLA's small-while-loop threshold (1 KiB) to that many bytes
      per iteration (appended to `XLA_FLAGS`): XLA then compiles a loop whose iteration
      touches fewer bytes into one function instead of running its body kernel by kernel,
      which makes the shield's backup rollouts at N <= 16 faster (docs/benchmarks.md). 0
      keeps XLA's threshold. It is left alone where `XLA_FLAGS` already sets
      `--xla_backend_extra_options`.

    Defaults: `small_loop_bytes` from `$MAMPS_SMALL_LOOP_BYTES`, else `SMALL_LOOP_BYTES`;
    `async_dispatch` True if `$MAMPS_ASYNC_DISPATCH` is 1, else False. The threshold changes
    how XLA compiles those loops, and with it float32 results in the last bit: a seed
    reproduces an episode bit for bit under one setting.

    Raises:
        ValueError: a threshold that is not a whole number of bytes.
        RuntimeError: JAX has already started its backends with other settings.
    """
    import jax
    from jax._src import xla_bridge

    flags, async_dispatch = cpu_settings(small_loop_bytes, async_dispatch, os.environ)
    current = os.environ.get("XLA_FLAGS", "")
    wants_dispatch = jax.config.values["jax_cpu_enable_async_dispatch"] != async_dispatch
    if flags == current and not wants_dispatch:
        return  # already configured (or the user's XLA_FLAGS choose the loop options)
    if xla_bridge.backends_are_initialized():
        raise RuntimeError(
            "mamps.configure_cpu() must be called before JAX's first computation: JAX's CPU "
            "backend has already started, and it reads these settings when it starts."
        )
    if flags:
        os.environ["XLA_FLAGS"] = flags
    jax.config.update("jax_cpu_enable_async_dispatch", async_dispatch)


def cpu_settings(
    small_loop_bytes: int | None, async_dispatch: bool | None, environ: Mapping[str, str]
) -> tuple[str, bool]:
    """`configure_cpu`'s settings: (the `XLA_FLAGS` it leaves, whether dispatch is async).

    Pure: reads the defaults from `environ` and changes nothing.
    """
    if small_loop_bytes is None:
        text = environ.get(SMALL_LOOP_ENV, "").strip() or str(SMALL_LOOP_BYTES)
        if not text.isdigit():
            raise ValueError(
                f"{SMALL_LOOP_ENV}={text!r} is invalid: it must be a whole number of bytes "
                "(0 keeps XLA's threshold)."
            )
        small_loop_bytes = int(text)
    if isinstance(small_loop_bytes, bool) or not isinstance(small_loop_bytes, int):
        raise ValueError(f"small_loop_bytes={small_loop_bytes!r} must be an int (bytes).")
    if small_loop_bytes < 0:
        raise ValueError(f"small_loop_bytes={small_loop_bytes} must be >= 0 (0 keeps XLA's).")
    if async_dispatch is None:
        async_dispatch = environ.get(ASYNC_DISPATCH_ENV, "") not in ("", "0")
    flags = environ.get("XLA_FLAGS", "")
    if small_loop_bytes > 0 and "xla_backend_extra_options" not in flags:
        option = f"--xla_backend_extra_options={_SMALL_LOOP_OPTION}={small_loop_bytes}"
        flags = f"{flags} {option}".strip()
    return flags, bool(async_dispatch)


if TYPE_CHECKING:
    from mamps import render
    from mamps.baselines import observation_policy
    from mamps.evaluate import evaluate_episodes
    from mamps.interop.jaxmarl import jaxmarl_env
    from mamps.interop.pettingzoo import pettingzoo_env
    from mamps.maddpg.policy import load_policy

_LAZY: dict[str, tuple[str, str | None]] = {
    "evaluate_episodes": ("mamps.evaluate", "evaluate_episodes"),
    "observation_policy": ("mamps.baselines", "observation_policy"),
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
    "brake_to_rest",
    "check_system",
    "configure_cpu",
    "evaluate_episodes",
    "is_recoverable",
    "jaxmarl_env",
    "load_policy",
    "observation_policy",
    "pettingzoo_env",
    "render",
    "rest_steps",
]
__version__ = "0.1.0"
