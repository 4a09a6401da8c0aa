"""What one environment step reports, shared by the PettingZoo and JaxMARL adapters.

Both adapters step through `mamps.episode.shielded_step` (the evaluation's and the trainer's
shielded step) and report the same per-agent quantities, computed here once.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax.numpy as jnp
from jax import Array

from mamps.cars import CarState, CarWorld
from mamps.episode import shielded_step


class Transition(eqx.Module):
    """One env step's results, per agent, computed inside the jitted step."""

    state: CarState  # the next state (not yet auto-reset)
    obs: Array  # (N, obs_dim) float32: world.observe(state)
    reward: Array  # (N,) float32: world.reward of the executed actions
    reached: Array  # (N,) bool: at its goal after the step
    safe: Array  # (N,) bool: world.safe_step over the transition
    invalid_action: Array  # (N,) bool: the proposed action was not finite
    use_learned: Array  # (N,) bool: the shield kept the proposed action (True without one)
    certified: Array  # () bool: the shield verified the result is recoverable (False without one)
    truncated: Array  # () bool: the episode has run world.episode_steps steps


@functools.cache
def make_shield(world: CarWorld, method: str | None) -> Any:
    """The `mamps.Shield` of `world` for `method`, or None (validates the method).

    One object per (world, method), so that the adapters' jitted steps are shared.
    """
    from mamps.shield import make_shield as by_name

    return by_name(world, method)


def transition(world: CarWorld, shield: Any, state: CarState, proposed: Array) -> Transition:
    """Shield `proposed` (N, 2) at `state`, step `world` and report what happened."""
    # 1) the one shielded step
    nxt, info = shielded_step(world, shield, state, proposed)
    # 2) what the agents see and earn
    obs = world.observe(nxt)
    reward = world.reward(state, info.actions, nxt)
    # 3) what the step did (a non-finite proposal counts even when the shield replaced it)
    invalid = nxt.invalid_action | ~jnp.all(jnp.isfinite(proposed), axis=-1)
    return Transition(
        state=nxt,
        obs=obs,
        reward=reward,
        reached=world.reached(nxt),
        safe=world.safe_step(state, nxt),
        invalid_action=invalid,
        use_learned=info.use_learned,
        certified=info.certified,
        truncated=world.truncated(nxt),
    )


def start(world: CarWorld, state: CarState) -> Transition:
    """The report of a fresh start `state`: no reward, no action, nothing replaced."""
    n = world.n_agents
    return Transition(
        state=state,
        obs=world.observe(state),
        reward=jnp.zeros(n, jnp.float32),
        reached=world.reached(state),
        safe=world.safe(state),
        invalid_action=jnp.zeros(n, bool),
        use_learned=jnp.ones(n, bool),
        certified=jnp.asarray(False),
        truncated=world.truncated(state),
    )


@functools.cache
def adapter_class(
    impl: type, name: str, import_base: Callable[[], type], maker: str, needs: str
) -> type:
    """`impl` as a subclass (named `name`) of the base class that `import_base` imports.

    The adapters import their framework (pettingzoo, jaxmarl) only when `maker` makes an
    environment; without it the error names the extra to install (`needs`: its packages).
    One class per adapter (cached), so that every environment of it has the same type.
    """
    try:
        base = import_base()
    except ImportError as err:
        raise ImportError(
            f"{maker} needs the interop extra: pip install 'mamps[interop]' ({needs})."
        ) from err
    return type(name, (impl, base), {"__module__": impl.__module__, "__doc__": impl.__doc__})
