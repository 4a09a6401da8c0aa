"""Disturbances of the car world: the slips a disturbed world's step is given.

A `CarWorld` with `disturbance=D` lets each car's position after the Euler update move by a
vector of length <= D v dt (its speed at the start of the step); `CarWorld.step(state,
actions, w)` applies a given slip w (N, 2). This module draws w for the evaluation, as a pure
function of the state and a key, so that episodes stay pure functions of their keys:

- "random": uniform in each car's disc of radius D v dt;
- "adversarial": each car pushed the full bound towards its nearest robot or obstacle
  (centre to centre), the push that closes the nearest gap fastest.

Below the episode program, which takes a `Disturb` function; above the world.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal, get_args

import jax
import jax.numpy as jnp
from jax import Array

from mamps.cars import CarState, CarWorld

Disturb = Callable[[CarState, Array], Array]
"""`disturb(state, key) -> w (N, 2)`, the slips of the step from `state`."""
DisturbanceMode = Literal["random", "adversarial"]
DISTURBANCE_MODES: tuple[str, ...] = get_args(DisturbanceMode)
"""How `mamps evaluate` and `mamps train` (`--disturbance-mode`) draw the slips (see the
module docs)."""


def _bound(world: CarWorld, state: CarState) -> Array:
    """(N,) the longest slip of each car on a step from `state`: D v dt."""
    return jnp.float32(world.disturbance * world.dt) * state.speeds


def random_slip(world: CarWorld) -> Disturb:
    """Slips uniform in each car's disc of radius D v dt."""

    def disturb(state: CarState, key: Array) -> Array:
        k_radius, k_angle = jax.random.split(key)
        n = world.n_agents
        radius = _bound(world, state) * jnp.sqrt(jax.random.uniform(k_radius, (n,)))
        angle = jax.random.uniform(k_angle, (n,), jnp.float32, -jnp.pi, jnp.pi)
        return radius[:, None] * jnp.stack([jnp.cos(angle), jnp.sin(angle)], axis=-1)

    return disturb


def adversarial_slip(world: CarWorld) -> Disturb:
    """Each car pushed the full bound towards its nearest other robot or obstacle."""

    def disturb(state: CarState, key: Array) -> Array:
        del key
        p = state.positions
        others = jnp.concatenate([p, state.obstacles])  # (N + M, 2)
        if others.shape[0] <= 1:
            return jnp.zeros_like(p)
        offset = others[None] - p[:, None]  # (N, N + M, 2): j - i
        dist_sq = jnp.sum(offset * offset, axis=-1)
        itself = jnp.arange(others.shape[0])[None] == jnp.arange(world.n_agents)[:, None]
        dist_sq = jnp.where(itself, jnp.inf, dist_sq)
        nearest = jnp.argmin(dist_sq, axis=1)
        toward = jnp.take_along_axis(offset, nearest[:, None, None], axis=1)[:, 0]
        length = jnp.sqrt(jnp.sum(toward * toward, axis=-1))
        unit = toward / jnp.where(length > 0, length, 1.0)[:, None]
        return _bound(world, state)[:, None] * unit

    return disturb


DISTURBANCES: dict[str, Callable[[CarWorld], Disturb]] = {
    "random": random_slip,
    "adversarial": adversarial_slip,
}


def make_disturbance(world: CarWorld, mode: str) -> Disturb | None:
    """The slips of `mode` for `world`, or None for an undisturbed world (disturbance 0)."""
    if mode not in DISTURBANCES:
        raise ValueError(
            f"disturbance_mode={mode!r} is unknown; choose from {', '.join(DISTURBANCE_MODES)}."
        )
    if world.disturbance == 0:
        return None
    return DISTURBANCES[mode](world)
