"""Reductions over short axes without XLA reduce ops, for programs run one call at a time.

XLA's CPU runtime allocates, on every execution of a compiled program, one placeholder for
each "thread-local" buffer of the program: the values of every reduce op's reducer
computation (its parameters and result, 3 for an `any`, 18 for the swerve's variadic
nearest-object search). The shield's batch-1 program at N = 4 had 75 of them and made 88
such allocations per call against 1 for a trivial function of the same arguments
(`perf stat` on uprobes, session 16), and a jitted function of 40 `jnp.any` over (4, 8)
ran 3.1x slower than the same 40 as unrolled `|` (benchmarks/call_overhead.py, "reduce ops").

So the world's and the shield's reductions over short axes (agents, neighbours, coordinates)
go through these: an axis of at most `UNROLL_MAX` elements is folded by elementwise ops on
its halves (`halving_fold`), which XLA fuses into the surrounding kernels; a longer one is a
plain `jnp` reduction. `any_`, `all_` and `min_` give the same values bit for bit either way
(and, or and min are exact in any order; min propagates NaN both ways).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

UNROLL_MAX = 16
"""Longest axis folded by elementwise ops; longer ones are reduced by XLA."""

T = TypeVar("T")


def halving_fold(op: Callable[[T, T], T], x: T, axis: int, size: int) -> T:
    """Reduce the pytree `x` along `axis` (of length `size` >= 1) by an idempotent `op`.

    `op` must be associative, commutative and idempotent (op(a, a) = a: or, and, min, a
    lexicographic min), so that the two halves may overlap: each level combines the first
    ceil(size / 2) slices with the last ones, ceil(log2(size)) levels in all (each level
    one elementwise op over half the slices: fewer and larger kernels than a fold slice by
    slice). The result keeps `axis` with length 1.
    """
    while size > 1:
        half = (size + 1) // 2
        first = jax.tree.map(lambda a, h=half: jax.lax.slice_in_dim(a, 0, h, axis=axis), x)
        last = jax.tree.map(
            lambda a, h=half, n=size: jax.lax.slice_in_dim(a, n - h, n, axis=axis), x
        )
        x = op(first, last)
        size = half
    return x


def _fold(
    op: Callable[[Array, Array], Array],
    fallback: Callable[..., Array],
    x: ArrayLike,
    axis: int | None,
    keepdims: bool,
) -> Array:
    x = jnp.asarray(x)
    if axis is None:
        if x.size == 0 or x.size > UNROLL_MAX:
            return fallback(x, axis=None, keepdims=keepdims)
        out = halving_fold(op, x.reshape(-1), 0, x.size)[0]
        return out.reshape((1,) * x.ndim) if keepdims else out
    axis = axis % x.ndim
    size = x.shape[axis]
    if size == 0 or size > UNROLL_MAX:
        return fallback(x, axis=axis, keepdims=keepdims)
    out = halving_fold(op, x, axis, size)
    return out if keepdims else jnp.squeeze(out, axis)


def any_(x: ArrayLike, axis: int | None = None, keepdims: bool = False) -> Array:
    """`jnp.any(x, axis)` (bool), unrolled over an axis of at most UNROLL_MAX elements."""
    return _fold(jnp.logical_or, jnp.any, jnp.asarray(x, bool), axis, keepdims)


def all_(x: ArrayLike, axis: int | None = None, keepdims: bool = False) -> Array:
    """`jnp.all(x, axis)` (bool), unrolled over an axis of at most UNROLL_MAX elements."""
    return _fold(jnp.logical_and, jnp.all, jnp.asarray(x, bool), axis, keepdims)


def min_(x: ArrayLike, axis: int | None = None, keepdims: bool = False) -> Array:
    """`jnp.min(x, axis)`, unrolled over an axis of at most UNROLL_MAX elements."""
    return _fold(jnp.minimum, jnp.min, x, axis, keepdims)
