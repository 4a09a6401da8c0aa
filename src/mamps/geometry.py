"""Geometry of discs in the plane: pairwise offsets, swept contact tests and a broad phase.

The car world's safety checks (`CarWorld.safe`, `safe_step`, `step_checks`, its reward and
the braking broad phase in `mamps.braking`) are all built from these functions, so that the
dense test and the broad phase compute each pair's contact with the same float operations.
"""

from __future__ import annotations

import functools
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


def sweep_pairs(
    lo: Array,
    hi: Array,
    gap: Array,
    allowed: Callable[[Array, Array], Array],
    window: int,
    wide_capacity: int,
    row_capacity: int,
    capacity: int,
) -> SweepPairs:
    """Every pair of boxes that come within `gap` of each other, by sort and sweep.

    Boxes are axis-aligned, `lo` and `hi` (K, 2) their corners. Boxes a and b are a candidate
    pair when their gaps along x and along y are both below `gap[a] + gap[b]` (each box's
    share of the pair's cut-off) and `allowed(a, b)` holds. The boxes are sorted by lo_x;
    each box is compared with the `window` boxes after it, and a box whose window does not
    reach past its own hi_x plus the largest possible gap (a wide box, or a crowd) is instead
    compared with every box, in one of `wide_capacity` dense rows. The candidates are packed
    into `capacity` slots, at most `row_capacity` per box (4 x that per wide box).
    `complete` is False when more wide boxes, pairs of one box or pairs turned up than there
    is room for: the list may then miss pairs, and the caller must not rely on it.
    Otherwise the list holds every candidate pair (some possibly twice), so it is exact as a
    broad phase: a pair left out is farther apart than the cut-off along x or y.
    """
    k = lo.shape[0]
    order = jnp.argsort(lo[:, 0], stable=True).astype(jnp.int32)
    lo_s, hi_s, gap_s = lo[order], hi[order], gap[order]
    reach = hi_s[:, 0] + gap_s + jnp.max(gap)  # the farthest lo_x a later partner can have
    ranks = jnp.arange(k, dtype=jnp.int32)
    beyond = jnp.minimum(ranks + window + 1, k - 1)
    covered = (ranks + window + 1 >= k) | (lo_s[beyond, 0] > reach)
    n_wide = jnp.sum(~covered)

    def overlap(lo_a: Array, hi_a: Array, lo_b: Array, hi_b: Array, g: Array) -> Array:
        return (
            (lo_b[..., 0] - hi_a[..., 0] < g)
            & (lo_a[..., 0] - hi_b[..., 0] < g)
            & (lo_b[..., 1] - hi_a[..., 1] < g)
            & (lo_a[..., 1] - hi_b[..., 1] < g)
        )

    # the windows: sorted rank r against r+1 .. r+W (only for covered boxes)
    def slide(a: Array) -> Array:
        return sliding_windows(a, window)  # (K, W, ...): a[r + 1 + w]

    lo_n, hi_n, gap_n, order_n = slide(lo_s), slide(hi_s), slide(gap_s), slide(order)
    a_win = jnp.broadcast_to(order[:, None], (k, window))
    b_win = order_n
    win_ok = (
        (ranks[:, None] + jnp.arange(1, window + 1)[None] < k)
        & covered[:, None]
        & overlap(lo_s[:, None], hi_s[:, None], lo_n, hi_n, gap_s[:, None] + gap_n)
        & allowed(a_win, b_win)
    )
    # the wide boxes: each against every box
    wide_rank = jnp.nonzero(~covered, size=wide_capacity, fill_value=0)[0]
    has_row = jnp.arange(wide_capacity) < n_wide
    a_wide = jnp.broadcast_to(order[wide_rank][:, None], (wide_capacity, k))
    b_wide = jnp.broadcast_to(ranks[None], (wide_capacity, k))
    lo_w, hi_w, gap_w = lo_s[wide_rank][:, None], hi_s[wide_rank][:, None], gap_s[wide_rank]
    wide_ok = (
        has_row[:, None]
        & (a_wide != b_wide)
        & overlap(lo_w, hi_w, lo[None], hi[None], gap_w[:, None] + gap[None])
        & allowed(a_wide, b_wide)
    )

    # each row's candidates to its first `row_capacity` slots (top_k: XLA's CPU cumsum over
    # all K x W flags would cost more than the rest of the sweep), then one packing
    def rows(ok: Array, a: Array, b: Array, room: int) -> tuple[Array, Array, Array, Array]:
        room = min(room, ok.shape[1])
        _, at = jax.lax.top_k(ok.astype(jnp.float32), room)
        count = jnp.sum(ok, axis=1)
        kept = jnp.arange(room)[None] < count[:, None]
        pick = functools.partial(jnp.take_along_axis, indices=at, axis=1)
        return kept, pick(a), pick(b), jnp.all(count <= room)

    win_kept, win_a, win_b, win_fits = rows(win_ok, a_win, b_win, row_capacity)
    wide_kept, wide_a, wide_b, wide_fits = rows(wide_ok, a_wide, b_wide, 4 * row_capacity)
    firsts = jnp.concatenate([win_a.ravel(), wide_a.ravel()])
    seconds = jnp.concatenate([win_b.ravel(), wide_b.ravel()])
    keep = jnp.concatenate([win_kept.ravel(), wide_kept.ravel()])
    slot = jnp.cumsum(keep, dtype=jnp.int32) - 1
    count = slot[-1] + 1
    target = jnp.where(keep & (slot < capacity), slot, capacity)  # capacity: dropped
    first = jnp.zeros(capacity + 1, jnp.int32).at[target].set(firsts)[:capacity]
    second = jnp.zeros(capacity + 1, jnp.int32).at[target].set(seconds)[:capacity]
    complete = (n_wide <= wide_capacity) & win_fits & wide_fits & (count <= capacity)
    return SweepPairs(
        first=first, second=second, count=jnp.minimum(count, capacity), complete=complete
    )


def sliding_windows(a: Array, window: int) -> Array:
    """(K, window, ...) with row r holding a[r + 1], ..., a[r + window] (edge-padded).

    Built from one tiled copy and a reshape (row w of a tiling with rows one longer than the
    array starts w elements further on), with no gather.
    """
    k = a.shape[0]
    padded = jnp.concatenate([a[1:], jnp.broadcast_to(a[-1:], (window, *a.shape[1:]))])
    length = padded.shape[0]  # k - 1 + window
    tiled = jnp.tile(padded, (window + 1,) + (1,) * (a.ndim - 1))
    rows = tiled[: window * (length + 1)].reshape(window, length + 1, *a.shape[1:])
    return jnp.moveaxis(rows[:, :k], 0, 1)


def broad_phase_slack(scale: Array) -> Array:
    """The distance added to a cut-off for coordinates of magnitude up to `scale` (m)."""
    return jnp.float32(BROAD_PHASE_SLACK) + jnp.float32(BROAD_PHASE_RELATIVE_SLACK) * scale
