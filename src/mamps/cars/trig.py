"""The float32 sine, cosine and tangent of the car world: Cephes' polynomials, fast on CPU.

XLA's CPU `sin`, `cos` and `tan` call libm element by element; these polynomials give the
same values to float32 accuracy and fuse into the kernels that use them. The Euler step
(`mamps.cars.dynamics`) and the swerve's geometry (`mamps.cars.clearances`) take their sin
and cos from here.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import jax.numpy as jnp
from jax import Array

from mamps.cars.state import F32

SinCos = Callable[[Array], tuple[Array, Array]]
"""A function of the headings giving (sin, cos)."""

SINCOS_LIMIT = 8192.0
"""|theta| up to which the step takes sin and cos from Cephes' float32 polynomials."""

_TANF = (9.38540185543e-3, 3.11992232697e-3, 2.44301354525e-2, 5.34112807005e-2,
          1.33387994085e-1, 3.33331568548e-1)  # fmt: skip
"""Cephes `tanf` coefficients for |x| <= pi/4 (S. L. Moshier, Cephes Math Library)."""


def tan_quarter_pi(x: Array) -> Array:
    """The tangent of x for |x| <= pi/4 in float32 (Cephes `tanf` without range reduction)."""
    z = x * x
    p = F32(_TANF[0])
    for c in _TANF[1:]:
        p = p * z + F32(c)
    return x + x * z * p


_SINF = (-1.9515295891e-4, 8.3321608736e-3, -1.6666654611e-1)
_COSF = (2.443315711809948e-5, -1.388731625493765e-3, 4.166664568298827e-2)
_PIO4F = (0.78515625, 2.4187564849853515625e-4, 3.77489497744594108e-8)
"""Cephes `sinf`/`cosf` coefficients and pi/4 in three parts (S. L. Moshier, Cephes)."""


def sincos_poly(x: Array) -> tuple[Array, Array]:
    """The sine and cosine of x in float32 by Cephes' `sinf`/`cosf`, for |x| <= SINCOS_LIMIT only.

    |x| is reduced by the nearest even multiple j of pi/4 (Cody-Waite: pi/4 in three parts,
    the first two exact in 8 and 11 bits, so their products with an even j <= 10432 are exact),
    both polynomials run on the remainder, and the quadrant picks and signs them. Absolute
    error <= 8e-8 over the range (NumPy's float32 sin and cos: 7e-8; tests/test_world.py).
    Beyond it the reduction loses accuracy.
    """
    ax = jnp.abs(x)
    j = (ax * F32(4 / math.pi)).astype(jnp.int32)
    j = j + (j & 1)
    y = j.astype(F32)
    z = ax
    for part in _PIO4F:
        z = z - y * F32(part)
    zz = z * z
    s = F32(_SINF[0])
    for coef in _SINF[1:]:
        s = s * zz + F32(coef)
    s = s * zz * z + z
    c = F32(_COSF[0])
    for coef in _COSF[1:]:
        c = c * zz + F32(coef)
    c = c * zz * zz - F32(0.5) * zz + F32(1)
    quadrant = (j >> 1) & 3  # |x| = quadrant * pi/2 + z (mod 2 pi)
    odd = (quadrant & 1) == 1
    sin_ax = jnp.where(odd, c, s)
    sin_ax = jnp.where(quadrant >= 2, -sin_ax, sin_ax)
    cos_ax = jnp.where(odd, s, c)
    cos_ax = jnp.where((quadrant == 1) | (quadrant == 2), -cos_ax, cos_ax)
    return jnp.where(x < 0, -sin_ax, sin_ax), cos_ax


def sincos_xla(x: Array) -> tuple[Array, Array]:
    """XLA's sine and cosine of x (what autodiff differentiates)."""
    return jnp.sin(x), jnp.cos(x)


def sincos(x: Array) -> tuple[Array, Array]:
    """The step's sin and cos: `sincos_poly` within SINCOS_LIMIT, XLA's beyond (and NaN)."""
    s, c = sincos_poly(x)
    ok = jnp.abs(x) <= SINCOS_LIMIT
    return jnp.where(ok, s, jnp.sin(x)), jnp.where(ok, c, jnp.cos(x))
