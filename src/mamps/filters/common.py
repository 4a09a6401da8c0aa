"""What every safety filter of the car world shares: its info and its checks of the input."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import Array

from mamps.cars import CarState, CarWorld

AS_PROPOSED_TOLERANCE = 2e-3
"""A car whose executed action is within this of its proposal, in each of accel (m/s^2) and
steer (rad), kept its proposal (the intervention fraction's test; `effective_actions`). Twice
the QP solver's tolerance."""


class FilterInfo(NamedTuple):
    """What a filter did at one state: the fields the episode program reads, and more.

    The fields `use_learned`, `certified` and `iterations` are those of `mamps.ShieldInfo`
    that `mamps.episode.shielded_step` reads.
    """

    use_learned: Array  # (N,) bool: car i executes its proposal (within the tolerance)
    certified: Array  # () bool: every QP of this decision was feasible (ORCA: always False)
    iterations: Array  # () int32: QPs solved (ORCA: 1, its one call)
    feasible: Array  # (N,) bool: the QP that decided car i was feasible (ORCA: all False)


def prepare(world: CarWorld, proposed: Array) -> tuple[Array, Array]:
    """(proposed float32, finite (N,) bool), the shape checked as the shields check it."""
    shape = (world.n_agents, world.action_dim)
    if jnp.shape(proposed) != shape:
        raise ValueError(f"proposed has shape {jnp.shape(proposed)}; this system needs {shape}.")
    proposed = jnp.asarray(proposed, jnp.float32)
    return proposed, jnp.all(jnp.isfinite(proposed), axis=-1)


def effective_actions(world: CarWorld, state: CarState, actions: Array) -> Array:
    """What actions (N, 2) do at `state`.

    The acceleration the speed clip lets through, the steer clipped to the box, and 0 for
    the steer of a car at rest (which turns nothing).
    """
    v = state.speeds
    accel = jnp.clip(actions[:, 0], -world.max_accel, world.max_accel)
    accel = (jnp.clip(v + accel * world.dt, 0.0, world.max_speed) - v) / world.dt
    steer = jnp.clip(actions[:, 1], -world.max_steer, world.max_steer)
    return jnp.stack([accel, jnp.where(v > 0, steer, 0.0)], axis=-1)


def executed_as_proposed(
    world: CarWorld, state: CarState, proposed: Array, actions: Array
) -> Array:
    """(N,) bool: car i's action does at `state` what its finite proposal does.

    Within AS_PROPOSED_TOLERANCE, in the terms of `effective_actions`.
    """
    gap = effective_actions(world, state, actions) - effective_actions(world, state, proposed)
    finite = jnp.all(jnp.isfinite(proposed), axis=-1)
    return finite & jnp.all(jnp.abs(gap) <= AS_PROPOSED_TOLERANCE, axis=-1)
