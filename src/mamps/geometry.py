"""Geometry of discs in the plane: pairwise offsets, swept contact tests and a broad phase.

The car world's safety checks (`CarWorld.safe`, `safe_step`, `step_checks`, its reward and
the braking broad phase in `mamps.cars.broad_phase`) are all built from these functions, so that the
dense test and the broad phase compute each pair's contact with the same float operations.
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

BROAD_PHASE_SLACK = 1e-3
"""Absolute distance (m) added to every broad-phase cut-off, far above float32 rounding."""
BROAD_PHASE_RELATIVE_SLACK = 1e-5
"""Distance added per metre of coordinate magnitude, for worlds far from the origin."""


def pairwise(a: Array, b: Array) -> tuple[Array, Array]:
    """The x and y components of a_i - b_j, each (len(a), len(b)).

    Kept as separate component arrays (no trailing axis of size 2), so that XLA fuses the
    distance tests into a few elementwise kernels.
    """
    return a[:, 0, None] - b[None, :, 0], a[:, 1, None] - b[None, :, 1]


def within(x: Array, y: Array, clear_sq: Array | np.ndarray) -> Array:
    """Whether the offset (x, y) is shorter than the clearance: x^2 + y^2 < clear_sq."""
    return x * x + y * y < clear_sq


def segment_within(
    x0: Array, y0: Array, x1: Array, y1: Array, clear_sq: Array | np.ndarray
) -> Array:
    """Whether r(s) = (x0, y0) + s ((x1, y1) - (x0, y0)) has |r(s)|^2 < clear_sq for an s in [0, 1].

    This is the closed-form closest approach of a relative motion that is linear in time over
    one Euler step. The interior minimum is |r0 x d|^2 / |d|^2 (r0 the start, d the
    displacement), reached when 0 < -r0.d < |d|^2; it is compared without a division. The
    endpoint tests are `within`, the test `safe` makes, so that swept-safe implies
    sampled-safe bit for bit. The result is symmetric bit for bit under negating all four
    inputs (the offset of j from i instead of i from j).
    """
    dx, dy = x1 - x0, y1 - y0
    dd = dx * dx + dy * dy
    b = x0 * dx + y0 * dy
    cross = x0 * dy - y0 * dx
    interior = (b < 0) & (b > -dd) & (cross * cross < clear_sq * dd)
    return interior | within(x0, y0, clear_sq) | within(x1, y1, clear_sq)


class SweepPairs(eqx.Module):
    """Result of `sweep_pairs`: a padded list of candidate pairs and whether it is complete."""

    first: Array  # (P,) int32: index of one box of the pair
    second: Array  # (P,) int32: index of the other box
    count: Array  # () int32: slots 0 .. count - 1 hold pairs (the rest is padding)
    complete: Array  # () bool: every candidate pair is in the list


WIDE_BLOCK = 16
"""Wide boxes compared with every box per iteration of `sweep_pairs`' wide loop."""


def sweep_pairs(
    lo: Array,
    hi: Array,
    gap: Array,
    allowed: Callable[[Array, Array], Array],
    window: int,
    wide_capacity: int,
    capacity: int,
    short_height: float | Array,
) -> SweepPairs:
    """Every pair of boxes that come within `gap` of each other, by sort and sweep in strips.

    Boxes are axis-aligned, `lo` and `hi` (K, 2) their corners. Boxes a and b are a candidate
    pair when their gaps along x and along y are both below `gap[a] + gap[b]` (each box's
    share of the pair's cut-off) and `allowed(a, b)` holds.

    The plane is cut into horizontal strips of height h twice, the second grid shifted by
    h / 2: two y values closer than h / 2 share a strip in at least one grid (the two grids'
    strip edges alternate h / 2 apart). h / 2 is the height of the tallest short box plus
    both cut-offs and a float32 margin, so the lo_y of two short boxes of a pair are closer
    than that. A box is short when it is no taller than `short_height` or than the
    (wide_capacity / 2)-th tallest box (so at most wide_capacity / 2 boxes are not). In each
    grid the boxes are sorted by (strip, lo_x) and each is compared with the `window` boxes
    after it; a pair is taken from the first grid where its boxes share a strip. At a fixed
    density the boxes per metre of a strip do not grow with K, so neither does `window`. A
    box that is not short, or whose window does not reach past its own hi_x plus the largest
    cut-off in either grid (a fast car, a crowd), is compared with every box instead, in one
    of `wide_capacity` dense rows. So each candidate pair is listed once, and a pair left
    out is farther apart than its cut-off along x or y: the list is exact as a broad phase.
    It is packed into `capacity` slots; `complete` is False when more wide boxes or more
    pairs turned up than there is room for (the list may then miss pairs, and the caller
    must not rely on it).
    """
    k = lo.shape[0]
    index = jnp.arange(k, dtype=jnp.int32)
    g_max = jnp.max(gap)
    # the strips' height: 2 (the tallest short box + both cut-offs + a float32 margin)
    height = hi[:, 1] - lo[:, 1]
    tall_count = max(1, min(k, wide_capacity // 2))
    tallest = jax.lax.top_k(jnp.where(height >= 0, height, jnp.inf), tall_count)[0]
    cut = jnp.minimum(tallest[0], jnp.maximum(tallest[-1], short_height))
    scale = jnp.max(jnp.where(jnp.isfinite(lo), jnp.abs(lo), 0))
    reach_y = 2 * g_max + broad_phase_slack(scale)
    half = cut + reach_y
    short = height + reach_y <= half  # False for NaN
    strip_of = [
        jnp.floor(jnp.clip(lo[:, 1] / (2 * half) + shift, -(2.0**30), 2.0**30)).astype(jnp.int32)
        for shift in (0.0, 0.5)
    ]

    def overlap(lo_a: Array, hi_a: Array, lo_b: Array, hi_b: Array, g: Array) -> Array:
        return (
            (lo_b[..., 0] - hi_a[..., 0] < g)
            & (lo_a[..., 0] - hi_b[..., 0] < g)
            & (lo_b[..., 1] - hi_a[..., 1] < g)
            & (lo_a[..., 1] - hi_b[..., 1] < g)
        )

    # each grid: sorted by (strip, lo_x); windows of the next `window` boxes
    grids = []
    covered = short
    for strip in strip_of:
        _, _, order = jax.lax.sort((strip, lo[:, 0], index), num_keys=2)
        s_strip, lo_s, hi_s, gap_s = strip[order], lo[order], hi[order], gap[order]
        beyond = jnp.minimum(index + window + 1, k - 1)
        fits = (
            (index + window + 1 >= k)
            | (s_strip[beyond] != s_strip)
            | (lo_s[beyond, 0] > hi_s[:, 0] + gap_s + g_max)
        )
        covered = covered & jnp.zeros(k, bool).at[order].set(fits)
        grids.append((order, s_strip, lo_s, hi_s, gap_s))
    wide = ~covered

    # the windows: sorted rank r against rank r + w (w = 1 .. W) as one (W, K) pass per grid
    # (one fused kernel each, and a program whose size does not grow with W: unrolled
    # shifts compile in about 0.4 s each)
    ahead = index[None] + jnp.arange(1, window + 1, dtype=jnp.int32)[:, None]  # (W, K)
    flags, seconds = [], []
    for g, (order, s_strip, lo_s, hi_s, gap_s) in enumerate(grids):
        narrow_s, first_strip_s = ~wide[order], strip_of[0][order]
        columns = (order, s_strip, lo_s, hi_s, gap_s, narrow_s, first_strip_s)
        at = jnp.minimum(ahead, k - 1)  # past the end: the last box, masked out below
        order_n, strip_n, lo_n, hi_n, gap_n, narrow_n, first_strip_n = (c[at] for c in columns)
        ok = (
            (ahead < k)
            & (strip_n == s_strip)
            & narrow_s
            & narrow_n
            & overlap(lo_s, hi_s, lo_n, hi_n, gap_s + gap_n)
            & allowed(order, order_n)
        )
        if g == 1:  # listed by the first grid already
            ok = ok & (first_strip_n != first_strip_s)
        flags.append(ok)
        seconds.append(order_n)
    # slots: a box's offset (a cumsum over the 2K boxes of both grids) plus the rank of the
    # shift among its flagged ones (running sums over the W shifts: XLA's CPU cumsum over all
    # 2K x W flags costs more than the rest of the sweep)
    ok = jnp.stack(flags)  # (2, W, K)
    running = ok[:, 0].astype(jnp.int32)
    ranks = [running]
    for w in range(1, window):
        running = running + ok[:, w]
        ranks.append(running)
    rank = jnp.stack(ranks, axis=1)  # (2, W, K)
    per_box = rank[:, -1].ravel()
    before = (jnp.cumsum(per_box, dtype=jnp.int32) - per_box).reshape(2, 1, k)
    slot = before + rank - 1
    target = jnp.where(ok & (slot < capacity), slot, capacity).ravel()  # capacity: dropped
    firsts = jnp.stack([jnp.broadcast_to(grid[0], (window, k)) for grid in grids])
    first = jnp.zeros(capacity + 1, jnp.int32).at[target].set(firsts.ravel())
    second = jnp.zeros(capacity + 1, jnp.int32).at[target].set(jnp.stack(seconds).ravel())
    count = jnp.sum(per_box, dtype=jnp.int32)

    # the wide boxes: each against every box, WIDE_BLOCK at a time
    n_wide = jnp.sum(wide, dtype=jnp.int32)
    rows = -(-wide_capacity // WIDE_BLOCK) * WIDE_BLOCK
    wide_at = jnp.nonzero(wide, size=rows, fill_value=0)[0].astype(jnp.int32)

    def wide_block(c: tuple[Array, Array, Array, Array]) -> tuple[Array, Array, Array, Array]:
        i, first, second, count = c
        a = jax.lax.dynamic_slice_in_dim(wide_at, i * WIDE_BLOCK, WIDE_BLOCK)
        live = i * WIDE_BLOCK + jnp.arange(WIDE_BLOCK) < jnp.minimum(n_wide, wide_capacity)
        b = index[None]
        ok = (
            live[:, None]
            & (a[:, None] != b)
            & (~wide[b] | (a[:, None] < b))  # a pair of wide boxes once
            & overlap(lo[a][:, None], hi[a][:, None], lo[None], hi[None], gap[a][:, None] + gap)
            & allowed(a[:, None], b)
        ).ravel()
        slot = count + jnp.cumsum(ok, dtype=jnp.int32) - 1
        target = jnp.where(ok & (slot < capacity), slot, capacity)
        first = first.at[target].set(jnp.broadcast_to(a[:, None], (WIDE_BLOCK, k)).ravel())
        second = second.at[target].set(jnp.broadcast_to(b, (WIDE_BLOCK, k)).ravel())
        return i + 1, first, second, count + jnp.sum(ok, dtype=jnp.int32)

    blocks = -(-jnp.minimum(n_wide, wide_capacity) // WIDE_BLOCK)
    _, first, second, count = jax.lax.while_loop(
        lambda c: c[0] < blocks, wide_block, (jnp.asarray(0, jnp.int32), first, second, count)
    )
    complete = (n_wide <= wide_capacity) & (count <= capacity)
    return SweepPairs(
        first=first[:capacity],
        second=second[:capacity],
        count=jnp.minimum(count, capacity),
        complete=complete,
    )


def broad_phase_slack(scale: Array) -> Array:
    """The distance added to a cut-off for coordinates of magnitude up to `scale` (m)."""
    return jnp.float32(BROAD_PHASE_SLACK) + jnp.float32(BROAD_PHASE_RELATIVE_SLACK) * scale
