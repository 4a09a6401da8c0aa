"""mamps.reductions: unrolled reductions equal jnp's, and the shield compiles without reduce ops."""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mamps
from mamps.reductions import UNROLL_MAX, all_, any_, halving_fold, min_

PAIRS = ((any_, jnp.any), (all_, jnp.all), (min_, jnp.min))


def _values(rng: np.random.Generator, shape: tuple[int, ...], kind: str) -> np.ndarray:
    if kind == "bool":
        return rng.random(shape) < 0.2  # mostly False: any_ and all_ both see mixed rows
    x = rng.choice(np.array([-1.5, -0.0, 0.0, 0.25, 3.0, np.inf, -np.inf], np.float32), shape)
    return np.where(rng.random(shape) < 0.05, np.float32(np.nan), x)  # NaN propagates


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal values, NaN where NaN (its sign aside) and the sign of every other value."""
    if a.dtype.kind != "f":
        return bool(np.array_equal(a, b))
    nan = np.isnan(a)
    return bool(
        np.array_equal(nan, np.isnan(b))
        and np.array_equal(a[~nan], b[~nan])
        and np.array_equal(np.signbit(a[~nan]), np.signbit(b[~nan]))
    )


@pytest.mark.parametrize("size", [1, 3, 8, 9, UNROLL_MAX + 1])
def test_unrolled_reductions_equal_jnp_bit_for_bit(size: int) -> None:
    rng = np.random.default_rng(size)
    for (ours, ref), kind in itertools.product(PAIRS, ("bool", "float")):
        x = _values(rng, (3, size, 2), kind)
        combos = list(itertools.product((0, 1, -1, 2, None), (False, True)))

        def every(a: jax.Array, fn=ours, combos=combos) -> list[jax.Array]:  # noqa: ANN001
            return [fn(a, axis=axis, keepdims=keep) for axis, keep in combos]

        # (3, size, 2) and (1, size, 1): axis=None folds the second when size <= UNROLL_MAX
        for arr in (x, x[:1, :, :1]):
            wants = [np.asarray(ref(arr, axis=axis, keepdims=keep)) for axis, keep in combos]
            for got in (every(arr), jax.jit(every)(arr)):  # eager and compiled
                for g, want, combo in zip(got, wants, combos, strict=True):
                    g = np.asarray(g)
                    assert g.shape == want.shape and g.dtype == want.dtype, (ours, combo)
                    assert _same(g, want), (ours, combo, g, want)


def test_unrolled_reductions_under_vmap_and_on_empty_axes() -> None:
    x = jnp.asarray(np.random.default_rng(0).random((5, 4, 7)) < 0.3)
    assert np.array_equal(jax.vmap(lambda a: any_(a, axis=1))(x), jnp.any(x, axis=2))
    assert np.array_equal(jax.vmap(lambda a: all_(a))(x), jnp.all(x, axis=(1, 2)))
    empty = jnp.zeros((3, 0), bool)
    assert np.array_equal(any_(empty, axis=1), jnp.any(empty, axis=1))
    assert np.array_equal(all_(empty, axis=1), jnp.all(empty, axis=1))


def test_halving_fold_is_a_lexicographic_min_over_pytrees() -> None:
    # the overlap of the halves is harmless for an idempotent op: (distance, index) pairs
    d = jnp.asarray([[3.0, 1.0, 1.0, 2.0, 1.0], [5.0, 4.0, 6.0, 4.0, 7.0]])
    i = jnp.broadcast_to(jnp.arange(5), d.shape)

    def lexmin(a: tuple[jax.Array, ...], b: tuple[jax.Array, ...]) -> tuple[jax.Array, ...]:
        first = (a[0] < b[0]) | ((a[0] == b[0]) & (a[1] < b[1]))
        return tuple(jnp.where(first, x, y) for x, y in zip(a, b, strict=True))

    dist, index = halving_fold(lexmin, (d, i), 1, 5)
    assert dist[:, 0].tolist() == [1.0, 4.0] and index[:, 0].tolist() == [1, 1]


def test_the_batch_1_shield_compiles_without_reducer_computations() -> None:
    # Each reduce op's reducer values cost XLA's CPU runtime an allocation per execution
    # (mamps.reductions); at N = 4 only the swerve's two min-reductions remain.
    world = mamps.CarWorld(n_agents=4, n_obstacles=4)
    state = world.reset(jax.random.key(0))
    proposed = jnp.tile(jnp.array([1.0, 0.3]), (4, 1))
    hlo = jax.jit(mamps.Shield(world, method="mamps")).lower(state, proposed).compile().as_text()
    assert hlo.count(" reduce(") <= 2 * 2  # the swerve's, in the first step and the rollout
