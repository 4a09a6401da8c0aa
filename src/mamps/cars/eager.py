"""The car world's eager calls: each world method as one compiled program outside a trace."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, ParamSpec, TypeVar

import jax
import jax.numpy as jnp

from mamps.cars.state import CarState

if TYPE_CHECKING:
    from mamps.cars.world import CarWorld

P = ParamSpec("P")
R = TypeVar("R")

EAGER_PROGRAMS = 256
"""Compiled programs kept by the car world's eager calls (see `compiled_when_eager`)."""


def compiled_when_eager(method: Callable[P, R]) -> Callable[P, R]:
    """`method` as one compiled program when called outside a trace; itself inside one.

    Called op by op, a world method dispatches dozens of tiny XLA operations (a README loop
    iteration with eager `observe`, `step` and `safe` takes about 25 ms; jitted, about 0.4 ms).
    Inside `jit`, `vmap`, `grad` or `scan` its arguments are tracers and it runs as written,
    so traced programs are unchanged. Eagerly the program is compiled once per world
    configuration, method and argument shapes (the world is hashable and its methods
    depend on its fields alone), and kept in a cache of EAGER_PROGRAMS entries. Either way
    each `CarState` argument is checked against the world (`check_state`) when the method
    is traced, so an eager call whose program is cached pays nothing for it.
    """

    @functools.wraps(method)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        if any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves((args, kwargs))):
            return checked(method, *args, **kwargs)
        world, *rest = args
        program: Callable[..., R] = eager_program(world, method)
        return program(*rest, **kwargs)

    return wrapper


def checked(method: Callable[..., R], *args: Any, **kwargs: Any) -> R:
    """`method(world, ...)` after `check_state` of each `CarState` argument."""
    world, *rest = args
    for value in (*rest, *kwargs.values()):
        if isinstance(value, CarState):
            check_state(world, value)
    return method(*args, **kwargs)


def check_state(world: CarWorld, state: CarState) -> None:
    """A clear error for a state of another world.

    Only each array's last axes are checked, so a batch of states still passes where the
    method broadcasts over it (`reached`, for one).
    """
    n, m = world.n_agents, world.n_obstacles
    want = {"agents": (n, 4), "goals": (n, 2), "obstacles": (m, 2), "invalid_action": (n,)}
    want |= {"slip": (n,)} | ({} if state.steer is None else {"steer": (n,)})
    for name, tail in want.items():
        shape = jnp.shape(getattr(state, name))
        if shape[len(shape) - len(tail) :] != tail:
            raise ValueError(
                f"state.{name} has shape {shape}; this world (n_agents={n}, n_obstacles={m}) "
                f"needs {tail}: is it a state of another world?"
            )


@functools.lru_cache(maxsize=EAGER_PROGRAMS)
def eager_program(world: object, method: Callable[..., R]) -> Callable[..., R]:
    """The compiled program of `method` bound to `world` (cached per world and method)."""

    @functools.wraps(method)  # the program keeps the method's name (compile logs, profiles)
    def program(*args: Any, **kwargs: Any) -> R:
        return checked(method, world, *args, **kwargs)

    return jax.jit(program)
