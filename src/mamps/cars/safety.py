"""The car world's safety: contacts at a state, swept contact over a step, early recovery."""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax.numpy as jnp
from jax import Array

from mamps.cars import robust
from mamps.cars.clearances import clearances, discs_clear
from mamps.cars.state import CarState
from mamps.geometry import pairwise, segment_within, within

if TYPE_CHECKING:
    from mamps.cars.world import CarWorld


def contacts(world: CarWorld, state: CarState, inflated: bool = True) -> Array:
    """(N, N + M) bool: agent i is closer than the clearance to agent j / obstacle k.

    `inflated`: the clearance inflated by the slips (see `robust.thresholds`); else the
    bare one.
    """
    clear_sq, mask = clearances(world)
    limit = robust.thresholds(world, state.slip) if inflated else clear_sq
    p = state.positions
    dx, dy = pairwise(p, jnp.concatenate([p, state.obstacles]))
    return within(dx, dy, limit) & mask


def safe_step(world: CarWorld, state: CarState, next_state: CarState) -> Array:
    """bool[N]: agent i is safe on the transition from state to next_state (`CarWorld.safe_step`).

    Swept: the closed-form closest approach on each pair's straight Euler segments, each
    clearance inflated by the larger slip of the segment's two ends. A disturbed world
    also requires that the backup's rollout from `state` can be trusted
    (`robust.trusted_step`).
    """
    if world.safety == "sampled":
        ok = world.safe(next_state)
    else:
        _, mask = clearances(world)
        limit = robust.thresholds(world, jnp.maximum(state.slip, next_state.slip))
        p0, p1, z = state.positions, next_state.positions, state.obstacles
        rel0 = pairwise(p0, jnp.concatenate([p0, z]))
        rel1 = pairwise(p1, jnp.concatenate([p1, z]))
        ok = ~jnp.any(segment_within(*rel0, *rel1, limit) & mask, axis=1)
    if world.disturbance > 0:
        ok = robust.trusted_step(world, state, ok)
    return ok


def recovers_within(world: CarWorld, state: CarState, steps: Array) -> Array:
    """bool[N]: the backup is sure to stop car i safely within `steps` steps from `state`.

    The shield's optional early decision (`mamps.system`), for the exact world only
    (disturbance > 0: all False). Whatever the backup steers, a car's remaining path
    is at most the backup's `stopping_bounds` reach, so every later position of car i lies
    in the disc of that radius around its position. Car i is sure when its disc is farther
    than the clearance from every other car's disc and from every obstacle, by an allowance
    of 1 mm per metre of the coordinates and reaches involved (float32 rounding over a
    rollout is below 0.1 mm per metre), and its stop takes at most `steps` steps: then
    no later step of car i can be unsafe (every point of a step between two points of
    the discs is in them, swept or sampled), and it comes to rest in time.
    """
    if world.disturbance > 0:
        return jnp.zeros(world.n_agents, bool)
    reach, stop_steps = world.backup_object.stopping_bounds(world, state.speeds)
    finite = jnp.isfinite(state.headings) & (stop_steps <= steps)
    return discs_clear(world, state, reach) & finite
