"""The car world's one dynamics: the Euler step of the kinematic bicycle, in float32.

`step` is what the environment, the shield's look-ahead, the trainer and the evaluation all
run; `euler` is the step's formula, which the broad phase runs on whole trajectories.
"""

from __future__ import annotations

import functools
import math
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
from jax import Array

from mamps.cars import robust, trig
from mamps.cars.backups import brake_action
from mamps.cars.state import F32, CarState
from mamps.cars.trig import SINCOS_LIMIT, SinCos

if TYPE_CHECKING:
    from mamps.cars.world import CarWorld

COND_MIN_AGENTS = 64
"""Batched agents from which the step branches (one `lax.cond`) instead of selecting."""


def step(
    world: CarWorld, state: CarState, actions: Array, disturbance: Array | None = None
) -> CarState:
    """One Euler step of the kinematic bicycle (`CarWorld.step`)."""
    # 1) sanitise and clip the actions
    actions = jnp.asarray(actions, F32)
    if actions.shape != (world.n_agents, world.action_dim):
        raise ValueError(
            f"actions has shape {actions.shape}; this world needs "
            f"{(world.n_agents, world.action_dim)} (one [accel, steer] per agent)."
        )
    invalid = ~jnp.all(jnp.isfinite(actions), axis=-1)
    actions = jnp.where(invalid[:, None], brake_action(world), actions)
    accel = jnp.clip(actions[:, 0], -world.max_accel, world.max_accel)
    steer = jnp.clip(actions[:, 1], -world.max_steer, world.max_steer)
    memory = world.backup_object.next_memory(world, state, accel, steer)
    # 2) integrate (explicit Euler, float32)
    agents = integrate(world, state.agents, accel, steer)
    # 3) the disturbance: a given slip moves the positions; none grows the predicted set
    slip = state.slip
    if disturbance is not None:
        agents = agents.at[:, :2].add(robust.bounded(world, state, disturbance))
    elif world.disturbance > 0:
        slip = slip + robust.slip_bound(world, state)
    return CarState(
        agents=agents,
        goals=state.goals,
        obstacles=state.obstacles,
        t=state.t + 1,
        invalid_action=invalid,
        slip=slip,
        steer=memory,
    )


def euler(world: CarWorld, agents: Array, accel: Array, steer: Array, sincos: SinCos) -> Array:
    """The Euler step's formula over any leading axes, with `sincos` for the heading."""
    x, y, v, theta = (agents[..., i] for i in range(4))
    dt = F32(world.dt)
    sin, cos = sincos(theta)
    return jnp.stack(
        [
            x + v * cos * dt,
            y + v * sin * dt,
            jnp.clip(v + accel * dt, F32(0), F32(world.max_speed)),
            theta + (v / F32(world.wheelbase)) * tan_steer(world, steer) * dt,
        ],
        axis=-1,
    )


def integrate(
    world: CarWorld, agents: Array, accel: Array, steer: Array, sincos: SinCos | None = None
) -> Array:
    """`euler` with the heading's sin and cos by `trig.sincos`, dispatched for speed.

    The values are always those of `sincos`, elementwise: Cephes' polynomials while
    |theta| <= SINCOS_LIMIT, XLA's sin and cos beyond. Unbatched and in small batches both
    are computed and selected; under a `vmap` of
    COND_MIN_AGENTS agents or more one `lax.cond` over the whole batch skips XLA's sin and
    cos when every heading is in range (always, in practice: a car turning as hard as it
    can takes over 10,000 steps to wind up 8192 rad), and XLA fuses the step into one
    polynomial kernel, which makes a batch-1024 step about 2.3x faster than computing
    both and selecting (benchmarks/world_step.py). Autodiff sees the plain formula with
    jnp.sin and jnp.cos.
    """
    sincos = trig.sincos if sincos is None else sincos

    @jax.custom_batching.custom_vmap
    def dispatch(a: Array, u: Array, d: Array) -> Array:
        return euler(world, a, u, d, sincos)

    @dispatch.def_vmap
    def batched(
        size: int, in_batched: list[bool], a: Array, u: Array, d: Array
    ) -> tuple[Array, bool]:
        a, u, d = (
            x if b else jnp.broadcast_to(x, (size, *x.shape))
            for x, b in zip((a, u, d), in_batched, strict=True)
        )
        if u.size < COND_MIN_AGENTS:
            return dispatch(a, u, d), True
        in_range = jnp.all(jnp.abs(a[..., 3]) <= SINCOS_LIMIT)
        fast = functools.partial(euler, world, sincos=trig.sincos_poly)
        return jax.lax.cond(in_range, fast, dispatch, a, u, d), True

    @jax.custom_jvp
    def integrate(a: Array, u: Array, d: Array) -> Array:
        return dispatch(a, u, d)

    @integrate.defjvp
    def integrate_jvp(
        primals: tuple[Array, Array, Array], tangents: tuple[Array, Array, Array]
    ) -> tuple[Array, Array]:
        plain = functools.partial(euler, world, sincos=trig.sincos_xla)
        return integrate(*primals), jax.jvp(plain, primals, tangents)[1]

    return integrate(agents, accel, steer)


def tan_steer(world: CarWorld, steer: Array) -> Array:
    """The tangent of a clipped steering angle, to float32 accuracy.

    XLA's CPU `tan` is a slow scalar path (about 7x `sin`, measured with jax 0.10.2), and
    would be most of the cost of a batched step. With max_steer <= pi/4 (the default) the
    argument never needs range reduction, so Cephes' single-precision polynomial
    (`trig.tan_quarter_pi`) gives the same values to about 1 ulp; wider steering falls back
    to `jnp.tan`.
    """
    if world.max_steer <= math.pi / 4:
        return trig.tan_quarter_pi(steer)
    return jnp.tan(steer)
