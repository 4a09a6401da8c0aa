"""Exact rest: a speed update whose braking ends at exactly zero, for any time step.

A stable set such as "at rest" (v == 0) is only reached if braking lands on 0 exactly. A
backup that brakes with u = -v / dt and a step that computes v + u dt do not get there:
XLA fuses v + u * dt into one multiply-add, which rounds once instead of twice, and at
dt = 0.03 almost no speed comes out exactly 0 (in NumPy most do; only a power-of-two dt is
exact both ways). Weakening the stable set to |v| <= eps instead lets a "stable" agent
drift. `brake_to_rest` is a select instead of arithmetic, so rest is exact; `rest_steps`
counts the steps it takes, for a system's `recovery_horizon`.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
from jax import Array


def brake_to_rest(v: Array, accel: Array, dt: float) -> Array:
    """The speed after accelerating `v` by `accel` for `dt`, braking exactly to rest.

    Where `accel` opposes `v` and would reach or pass zero within the step
    (|v| <= |accel| dt), the result is exactly 0; elsewhere it is v + accel dt. With full
    braking, accel = -sign(v) a_max, this is where(|v| <= a_max dt, 0, v - sign(v) a_max dt):
    a speed that falls by a_max dt per step and then stays at 0 (accel = 0 at v = 0 keeps
    it there). Elementwise, any shape; pure and traceable.
    """
    v, accel = jnp.asarray(v), jnp.asarray(accel)
    stops = (v * accel < 0) & (jnp.abs(v) <= jnp.abs(accel) * dt)
    return jnp.where(stops, jnp.zeros_like(v + accel), v + accel * dt)


def rest_steps(max_speed: float, max_accel: float, dt: float) -> int:
    """Steps of full braking (`brake_to_rest`, float32) that bring `max_speed` to exactly 0.

    Counted with the float32 update itself, plus one step to spare in case XLA's fused
    multiply-add rounds a decrement differently. A backup rollout that must see an agent at
    full speed come to rest needs `rest_steps(...) + 1` states (the start state, then one
    per step): a system's `recovery_horizon`.
    """
    for name, value in (("max_speed", max_speed), ("max_accel", max_accel), ("dt", dt)):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name}={value!r} is invalid: it must be a finite number > 0.")
    v, decrement = np.float32(max_speed), np.float32(max_accel) * np.float32(dt)
    steps = 0
    while v > 0:
        v = np.float32(0) if v <= decrement else np.float32(v - decrement)
        steps += 1
    return steps + 1
