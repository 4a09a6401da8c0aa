"""The slip tube of a disturbed car world (`CarWorld.disturbance` D > 0; docs/robust.md).

A disturbed car's position after each Euler step may slip by up to D v dt. The model's
prediction (`CarWorld.step` without a disturbance) carries each car's accumulated bound in
`CarState.slip`; the safety checks inflate every clearance by the slips (`thresholds`), and
a shield trusts a backup rollout only where the backup's actions cannot change within the
slips (`Backup.trusted`: the swerve's `swerve_determined` or `clear_whatever_it_steers`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax.numpy as jnp
import numpy as np
from jax import Array

from mamps.cars.clearances import clear_lengths, clearances, discs_clear, in_car_frames
from mamps.cars.state import F32, CarState

if TYPE_CHECKING:
    from mamps.cars.world import CarWorld

SLIP_ROUNDING = 2.0**-20
"""Float32 rounding allowance per step and per metre of |x| + |y| in a disturbed world's
predicted slip (see `slip_bound`); about 4 ulps."""


def slip_bound(world: CarWorld, state: CarState) -> Array:
    """(N,) how far a step from `state` may move each car off its Euler position.

    D v dt, plus a float32 rounding allowance of SLIP_ROUNDING (1 + |x| + |y|) for a
    moving car: two predictions from positions a slip apart round differently by a few
    ulps per step, and the allowance keeps the prediction from the next real state inside
    the one made from this state (the robust Theorem 1's induction; docs/robust.md).
    """
    p, v = state.positions, state.speeds
    scale = F32(1) + jnp.abs(p[:, 0]) + jnp.abs(p[:, 1])
    moving = v > 0
    return jnp.where(
        moving, F32(world.disturbance * world.dt) * v + F32(SLIP_ROUNDING) * scale, F32(0)
    )


def bounded(world: CarWorld, state: CarState, disturbance: Array) -> Array:
    """The slips (N, 2), each scaled to length <= D v dt (non-finite ones: 0)."""
    w = jnp.asarray(disturbance, F32)
    if w.shape != (world.n_agents, 2):
        raise ValueError(
            f"disturbance has shape {w.shape}; this world needs {(world.n_agents, 2)}."
        )
    w = jnp.where(jnp.all(jnp.isfinite(w), axis=-1, keepdims=True), w, F32(0))
    bound = F32(world.disturbance * world.dt) * state.speeds
    length = jnp.sqrt(jnp.sum(w * w, axis=-1))
    shrink = jnp.where(length > bound, bound / jnp.maximum(length, F32(1e-30)), F32(1))
    return w * shrink[:, None]


def thresholds(world: CarWorld, slip: Array) -> Array | np.ndarray:
    """Squared contact distances (N + M,), or (N, N + M) inflated by the slips.

    With disturbance 0 the clearances alone (`slip` is ignored). Else pair (i, j) is
    tested against (c_ij + slip_i + slip_j)^2 and (i, obstacle k) against
    (c_ik + slip_i)^2: the true positions lie within the slips of the nominal ones.
    """
    if world.disturbance == 0:
        return clearances(world)[0]
    clear = clear_lengths(world)  # squared: `clear_sq`, so zero slips test the same
    others = jnp.concatenate([slip, jnp.zeros(world.n_obstacles, F32)])
    reach = clear[None] + slip[:, None] + others[None]
    return reach * reach


def trusted_step(world: CarWorld, state: CarState, ok: Array) -> Array:
    """`ok` (bool[N], a step's safety) where a disturbed world's backup can be trusted.

    A moving car whose backup's actions may change within the slips (`Backup.trusted`
    False) counts as unsafe: the slip-inflated checks bound only the nominal rollout
    shifted by the slips. A car at rest stays at rest under every backup.
    """
    sure = world.backup_object.trusted(world, state)
    if sure is None:
        return ok
    return ok & (sure | (state.speeds == 0))


def clear_whatever_it_steers(world: CarWorld, state: CarState) -> Array:
    """bool[N]: car i cannot touch anything before it stops, however any car steers.

    Every later true position of car j lies in the disc around its (x, y) of radius
    slip_j + (1 + D) R_j, R_j the backup's stopping reach from its speed (its remaining path
    under the backup, whatever the steering; the slips on that path add at most D R_j).
    Car i is clear when its disc is farther than the clearance from every other car's disc
    and every obstacle, by 1 mm per metre of the coordinates and radii involved (float32
    rounding). The discs of a later state lie within these, so the rule holds on from
    here: where it holds, the swerve's steering need not be determined.
    """
    reach, _ = world.backup_object.stopping_bounds(world, state.speeds)
    return discs_clear(world, state, reach * F32(1 + world.disturbance) + state.slip)


def swerve_determined(world: CarWorld, state: CarState) -> Array:
    """bool[N]: the swerve steers car i alike for every position within the slips.

    The swerve's steering is a function of the positions, which slip moves: only where it
    cannot change is a disturbed backup rollout the nominal one shifted by the slips (the
    same speeds and headings), so that the slip-inflated checks bound it. Sufficient
    conditions, by 1-Lipschitz margins with e_ij = slip_i + slip_j (slip_i for an
    obstacle), on the objects that may be ahead (`ahead_ij + e_ij > 0`): there are none
    (it goes straight), or some object is surely ahead (`ahead_ij > e_ij`) and every
    object that may be the nearest one ahead (may be ahead, and `d_ij - e_ij <= u_i`, u_i
    the least `d_ik + e_ik` over the objects surely ahead, a bound on the true nearest
    distance) lies surely on one and the same side (`left_ij > e_ij` for all of them, or
    `-left_ij > e_ij` for all): whichever of them is the nearest, the swerve turns away
    from that side, in the nominal state as in every true one. Each margin only grows
    as the slips shrink within their discs, so a state of a later rollout, which lies
    within the tube of an earlier one, passes where the earlier one did. Where the
    conditions fail, `CarWorld.safe_step` counts the car unsafe (conservative).
    """
    mask, dx, dy, ahead, left = in_car_frames(world, state)
    r = state.slip
    slips = r[:, None] + jnp.concatenate([r, jnp.zeros(world.n_obstacles, F32)])[None]
    # plus a rounding allowance: the steering's own program may round ahead and left
    # differently by an ulp or so, which decides where a margin is zero (a car at rest,
    # an obstacle); scaled with the slips too, so that the margins stay monotone
    e = slips * F32(1 + 1e-5) + F32(1e-6) * (1 + jnp.abs(dx) + jnp.abs(dy))
    dist = jnp.sqrt(dx * dx + dy * dy)
    possible = mask & (ahead + e > 0)
    sure = mask & (ahead > e)
    bound = jnp.min(jnp.where(sure, dist + e, jnp.inf), axis=1, keepdims=True)
    nearest = possible & (dist - e <= bound)  # may be the nearest object ahead
    one_side = jnp.all(~nearest | (left > e), axis=1) | jnp.all(~nearest | (-left > e), axis=1)
    return jnp.where(jnp.any(possible, axis=1), jnp.any(sure, axis=1) & one_side, True)
