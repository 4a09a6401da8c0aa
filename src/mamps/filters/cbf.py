"""CBF-QP safety filters for the car world: centralised (one QP) and decentralised (one per car).

The barrier is the field's high-order CBF on the squared centre distance (Xiao and Belta,
"High-order control barrier functions", IEEE TAC 2022; with both class-K functions linear
and equal, the exponential CBF of Nguyen and Sreenath, ACC 2016). For a car i and a car or
obstacle j at clearance D (`CarWorld.agent_clearance`, `obstacle_clearance`),

    h = |p_i - p_j|^2 - D^2,    psi_1 = h' + alpha h,    psi_1' + alpha psi_1 >= 0,

that is h'' + 2 alpha h' + alpha^2 h >= 0, which keeps h >= 0 from a start with h >= 0 and
psi_1 >= 0. h has relative degree 2 in the bicycle's inputs, and through the input
transformation u = (a / max_accel, tan(steer) / tan(max_steer)) (exact and invertible on the
steering box) the acceleration of a car's centre is affine in u:

    p_i'' = max_accel u_a e_i + (v_i^2 tan(max_steer) / L) u_s e_i^perp,

e_i its heading and L the wheelbase, so each constraint is linear in u and the filter is a
QP. The QP follows the CBF-QP baselines of GCBF+ (Zhang et al., "GCBF+: A neural graph
control barrier function framework for distributed safe multi-agent control", IEEE T-RO
2025): the cost 1/2 |u - u_ref|^2 (u_ref the proposal, clipped to the box), one slack
sigma >= 0 per constraint with cost 1e3 sigma + 5 sigma^2, the action box as bounds, and
for the decentralised form (`cbf-dec`) each car's QP over its k = 3 nearest neighbours
(cars or obstacles), half the responsibility for a car pair and all of it for an obstacle.
The box is tightened by what one Euler step can do to the speed (a car at rest cannot
brake, a car at max_speed cannot accelerate), so that the QP knows the car cannot reverse.

Infeasibility: the slacks keep every QP solvable; a QP is infeasible where a slack exceeds
`SLACK_TOLERANCE` or the solver (qpax's primal-dual interior point method, batched and pure
JAX, run in float64) fails: its iterate is not finite or misses a row by more than
`SOLVED_TOLERANCE`. A car whose QP failed brakes straight. The info's `certified` is True
exactly when every QP of the decision was feasible.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from mamps.cars import CarState, CarWorld
from mamps.filters.common import FilterInfo, executed_as_proposed, prepare

SLACK_PENALTY = 1e3
"""Linear cost of a unit of slack (GCBF+'s relax_penalty)."""
SLACK_QUADRATIC = 10.0
"""Quadratic cost weight of the slacks (GCBF+'s slack block of the Hessian); the cost is
1/2 of it times sigma^2."""
SLACK_TOLERANCE = 1e-3
"""A slack above this (in the constraint's units, m^2 / s^2) makes the QP infeasible."""
NEIGHBOURS = 3
"""k: the decentralised QP's nearest neighbours (GCBF+'s k)."""
DEFAULT_ALPHA = 5.0
"""The class-K gain alpha (1/s) of both CBF orders (docs/filters.md: the sweep)."""
CENTRAL_MAX_AGENTS = 16
"""Largest N for the centralised QP: its dense KKT system grows as (2 N + pairs)^3."""
SOLVER_TOLERANCE = 1e-4
"""qpax's convergence tolerance."""
SOLVER_ITERATIONS = 50
"""qpax's iteration limit."""
SOLVED_TOLERANCE = 1e-3
"""The QP counts as solved where its iterate meets every row within this."""
ACTIVE_GAP = 1e-2
"""A CBF row within this of equality at the solver's iterate is active (see `_qp`)."""


class _Terms(NamedTuple):
    """The CBF constraints of one car against its neighbours (k of them)."""

    self_coeff: Array  # (k, 2): d(h'')/du_i, the constraint's coefficients on car i's inputs
    other_coeff: Array  # (k, 2): d(h'')/du_j (zeros for an obstacle)
    drift: Array  # (k,) the rest of h'' + 2 alpha h' + alpha^2 h (zero inputs)
    other: Array  # (k,) int32: index j of the other car, or -1 for an obstacle


def _gains(world: CarWorld, state: CarState) -> tuple[Array, Array, Array]:
    """Headings e (N, 2), normals e^perp (N, 2) and the inputs' accelerations (N, 2).

    Column 0 of the last: m/s^2 of the centre along e per unit u_a; column 1 along e^perp
    per unit u_s.
    """
    theta, v = state.headings, state.speeds
    e = jnp.stack([jnp.cos(theta), jnp.sin(theta)], axis=-1)
    perp = jnp.stack([-jnp.sin(theta), jnp.cos(theta)], axis=-1)
    scale = jnp.stack(
        [
            jnp.full_like(v, world.max_accel),
            v * v * math.tan(world.max_steer) / world.wheelbase,
        ],
        axis=-1,
    )
    return e, perp, scale


def _pair_terms(
    world: CarWorld, state: CarState, alpha: float, i: Array, j: Array
) -> tuple[Array, Array, Array]:
    """(self_coeff (2,), other_coeff (2,), drift ()) of car i against object j.

    j < N is car j, j >= N obstacle j - N.
    """
    n = world.n_agents
    e, perp, scale = _gains(world, state)
    p = state.positions
    objects = jnp.concatenate([p, state.obstacles])
    is_car = j < n
    jc = jnp.minimum(j, n - 1)
    vel = state.speeds[:, None] * e
    dp = p[i] - objects[j]
    dv = vel[i] - jnp.where(is_car, vel[jc], jnp.zeros(2))
    clear = jnp.where(is_car, world.agent_clearance, world.obstacle_clearance)
    h = dp @ dp - clear * clear
    h_dot = 2 * dp @ dv
    drift = 2 * dv @ dv + 2 * alpha * h_dot + alpha * alpha * h
    own = 2 * jnp.stack([dp @ e[i], dp @ perp[i]]) * scale[i]
    theirs = -2 * jnp.stack([dp @ e[jc], dp @ perp[jc]]) * scale[jc]
    return own, jnp.where(is_car, theirs, 0.0), drift


def input_bounds(world: CarWorld, state: CarState) -> tuple[Array, Array]:
    """(lower, upper) (N, 2) on u: the box, tightened by what one step does to the speed."""
    v = state.speeds
    reach = world.max_accel * world.dt
    lo_a = jnp.maximum(-1.0, -v / reach)
    hi_a = jnp.minimum(1.0, (world.max_speed - v) / reach)
    hi_a = jnp.maximum(hi_a, lo_a)
    ones = jnp.ones_like(v)
    return jnp.stack([lo_a, -ones], -1), jnp.stack([hi_a, ones], -1)


def to_inputs(world: CarWorld, actions: Array) -> Array:
    """The inputs u (N, 2) of actions [accel, steer] clipped to the box."""
    a = jnp.clip(actions[:, 0], -world.max_accel, world.max_accel) / world.max_accel
    steer = jnp.clip(actions[:, 1], -world.max_steer, world.max_steer)
    return jnp.stack([a, jnp.tan(steer) / math.tan(world.max_steer)], axis=-1)


def to_actions(world: CarWorld, u: Array) -> Array:
    """Actions [accel, steer] (N, 2) of inputs u (the inverse of `to_inputs` on the box)."""
    u = jnp.clip(u, -1.0, 1.0)
    steer = jnp.arctan(u[:, 1] * math.tan(world.max_steer))
    return jnp.stack([u[:, 0] * world.max_accel, steer], axis=-1).astype(jnp.float32)


class QPSolution(NamedTuple):
    """The QP's solution for one decision, with what the checks need."""

    u: Array  # (N, 2) inputs (see `to_inputs`)
    slack: Array  # (C,) slack of each CBF constraint (C: all pairs, or N k)
    coeffs: Array  # (C, 2 N) each CBF constraint's coefficients on the stacked inputs
    rhs: Array  # (C,) constraint c: coeffs @ u.ravel() + slack >= -rhs
    solved: Array  # (N,) bool: the QP that decided car i was solved (`_qp`)
    feasible: Array  # (N,) bool: ... and its slacks are within SLACK_TOLERANCE


class QPData(NamedTuple):
    """One slack-relaxed CBF-QP: min 1/2 x' diag(q_diag) x + q_lin' x s.t. g x <= h.

    x = [u, slack]: the inputs (2 n) of the QP's cars, then one slack per CBF row. May carry
    leading batch axes (one QP each).
    """

    q_diag: Array  # (2 n + C,) the cost's diagonal Hessian
    q_lin: Array  # (2 n + C,) the cost's linear term
    g: Array  # (2 C + 4 n, 2 n + C) the inequality rows: CBF rows, then the box, slack >= 0
    h: Array  # (2 C + 4 n,)


def qp_data(u_ref: Array, coeffs: Array, rhs: Array, lower: Array, upper: Array) -> QPData:
    """The QP of rows coeffs @ u + slack >= -rhs, slack >= 0 and lower <= u <= upper.

    Its cost is 1/2 |u - u_ref|^2 + SLACK_PENALTY sum(slack) + 1/2 SLACK_QUADRATIC
    sum(slack^2) (up to a constant); u_ref, lower and upper are (2 n,), coeffs (C, 2 n).
    """
    n_u, n_c = u_ref.shape[0], rhs.shape[0]
    q_diag = jnp.concatenate([jnp.ones(n_u), jnp.full(n_c, SLACK_QUADRATIC)])
    q_lin = jnp.concatenate([-u_ref, jnp.full(n_c, SLACK_PENALTY)])
    g_box, h_box = _box_rows(lower, upper, n_u, n_c)
    g_cbf = -jnp.concatenate([coeffs, jnp.eye(n_c)], axis=1)
    return QPData(q_diag, q_lin, jnp.concatenate([g_cbf, g_box]), jnp.concatenate([rhs, h_box]))


def solve_qp(qp: QPData) -> Array:
    """The solution x (float32) of `qp` by qpax in float64: the filters' one solver.

    float64 because qpax floors its slacks and duals at sqrt(eps): in float32 the
    complementarity residual of a constraint at the slack penalty's dual (1e3) stays near
    0.3, far above any useful tolerance; in float64 it is 1.5e-5. `qp` may carry leading
    batch axes (see `_solve_many`).
    """
    batch = qp.q_lin.shape[:-1]
    flat = [a.reshape(-1, *a.shape[len(batch) :]) for a in qp]
    return _solve_many(*flat).reshape(*batch, -1)


@jax.custom_batching.custom_vmap
def _solve_many(q_diag: Array, q_lin: Array, g: Array, h: Array) -> Array:
    """`_solve` of a batch (leading axis), traced in float64 under every transformation.

    A custom vmap, so that a vmap applied later (the episodes' over the scan that holds
    the filter) merges its axis into this one instead of re-batching float64 operations
    outside the float64 context, which would cast them to float32.
    """
    import qpax

    def one(qd: Array, ql: Array, gg: Array, hh: Array) -> Array:
        n = ql.shape[0]
        f64 = jnp.float64
        x = qpax.solve_qp(
            jnp.diag(qd.astype(f64)),
            ql.astype(f64),
            jnp.zeros((0, n), f64),
            jnp.zeros(0, f64),
            gg.astype(f64),
            hh.astype(f64),
            solver_tol=SOLVER_TOLERANCE,
            max_iter=SOLVER_ITERATIONS,
        )[0]
        return x.astype(jnp.float32)

    with jax.enable_x64(True):
        return jax.vmap(one)(q_diag, q_lin, g, h)


@_solve_many.def_vmap
def _solve_many_batched(axis_size: int, in_batched: list[bool], *args: Array) -> tuple[Array, bool]:
    args = tuple(
        a if b else jnp.broadcast_to(a, (axis_size, *a.shape))
        for a, b in zip(args, in_batched, strict=True)
    )
    count = args[0].shape[1]
    x = _solve_many(*(a.reshape(axis_size * count, *a.shape[2:]) for a in args))
    return x.reshape(axis_size, count, -1), True


def _box_rows(lower: Array, upper: Array, n_u: int, n_slack: int) -> tuple[Array, Array]:
    """Rows of g x <= h for lower <= u <= upper and slack >= 0 (x = [u, slack])."""
    eye_u = jnp.eye(n_u, n_u + n_slack)
    eye_s = jnp.eye(n_slack, n_u + n_slack, k=n_u)
    g = jnp.concatenate([eye_u, -eye_u, -eye_s])
    h = jnp.concatenate([upper, -lower, jnp.zeros(n_slack)])
    return g, h


def _qp(u_ref: Array, coeffs: Array, rhs: Array, lower: Array, upper: Array) -> tuple[Array, ...]:
    """(u, slack, solved) of the slack-relaxed CBF-QP over the cars' inputs `u_ref` (2 n,).

    Rows coeffs @ u + slack >= -rhs, slack >= 0, lower <= u <= upper. A car in no row
    that is active at the solver's iterate (within ACTIVE_GAP) gets u_ref clipped to its
    bounds exactly: in the QP's solution a car without an active row has that optimum (an
    interior-point iterate stays a little inside active bounds); if that breaks a row, the
    iterate is kept. Where the clipped u_ref meets every row with no slack, it is the
    solution and is returned as it is. `solved`: the iterate is finite and meets every row within
    `SOLVED_TOLERANCE`.
    """
    n_u, n_c = u_ref.shape[0], rhs.shape[0]
    qp = qp_data(u_ref, coeffs, rhs, lower, upper)
    x = solve_qp(qp)
    u, slack = x[:n_u], jnp.maximum(x[n_u:], 0.0)
    solved = jnp.all(jnp.isfinite(x)) & jnp.all(qp.g @ x - qp.h <= SOLVED_TOLERANCE)
    active = coeffs @ u + slack + rhs <= ACTIVE_GAP  # (C,)
    cars = jnp.abs(coeffs).reshape(n_c, -1, 2).sum(-1) > 0  # (C, n): the rows' cars
    free = ~jnp.any(active[:, None] & cars, axis=0)
    polished = jnp.where(jnp.repeat(free, 2), jnp.clip(u_ref, lower, upper), u)
    keeps = jnp.all(coeffs @ polished + slack + rhs >= 0)
    u = jnp.where(keeps, polished, u)
    clipped = jnp.clip(u_ref, lower, upper)
    ref_ok = jnp.all(coeffs @ clipped + rhs >= 0)  # then the clipped u_ref is the solution
    u = jnp.where(ref_ok, clipped, u)
    return u, jnp.where(ref_ok, 0.0, slack), solved | ref_ok


def central_rows(world: CarWorld, state: CarState, alpha: float) -> tuple[Array, Array]:
    """(coeffs (C, 2 N), rhs (C,)): one CBF row per car pair and car-obstacle pair."""
    n, m = world.n_agents, world.n_obstacles
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    pairs += [(i, n + k) for i in range(n) for k in range(m)]
    if not pairs:
        return jnp.zeros((0, 2 * n)), jnp.zeros(0)
    ii = jnp.asarray([p[0] for p in pairs], jnp.int32)
    jj = jnp.asarray([p[1] for p in pairs], jnp.int32)
    own, theirs, drift = jax.vmap(lambda i, j: _pair_terms(world, state, alpha, i, j))(ii, jj)
    rows = jnp.arange(len(pairs))
    coeffs = jnp.zeros((len(pairs), n, 2))
    coeffs = coeffs.at[rows, ii].add(own)
    coeffs = coeffs.at[rows, jnp.minimum(jj, n - 1)].add(theirs)
    return coeffs.reshape(len(pairs), 2 * n), drift


def central_solution(world: CarWorld, state: CarState, u_ref: Array, alpha: float) -> QPSolution:
    """The centralised QP: all N inputs, one constraint per car pair and car-obstacle pair."""
    n = world.n_agents
    coeffs, drift = central_rows(world, state, alpha)
    lower, upper = input_bounds(world, state)
    if not drift.shape[0]:
        u = jnp.clip(u_ref, lower, upper)
        ok = jnp.ones(n, bool)
        return QPSolution(u, jnp.zeros(0), jnp.zeros((0, 2 * n)), jnp.zeros(0), ok, ok)
    u, slack, ok = _qp(u_ref.ravel(), coeffs, drift, lower.ravel(), upper.ravel())
    feasible = ok & jnp.all(slack <= SLACK_TOLERANCE)
    return QPSolution(
        u=u.reshape(n, 2),
        slack=slack,
        coeffs=coeffs,
        rhs=drift,
        solved=jnp.full(n, ok),
        feasible=jnp.full(n, feasible),
    )


def nearest(world: CarWorld, state: CarState, k: int) -> Array:
    """(N, k) int32: each car's k nearest other objects (j < N a car, else obstacle j - N)."""
    n = world.n_agents
    p = state.positions
    objects = jnp.concatenate([p, state.obstacles])
    d = jnp.sum((p[:, None] - objects[None]) ** 2, axis=-1)
    d = jnp.where(jnp.eye(n, n + world.n_obstacles, dtype=bool), jnp.inf, d)
    d = jnp.where(jnp.isnan(d), jnp.inf, d)
    return jax.lax.top_k(-d, k)[1].astype(jnp.int32)


def decentral_rows(world: CarWorld, state: CarState, alpha: float) -> tuple[Array, Array]:
    """(own (N, k, 2), rhs (N, k)): car i's rows against its k nearest objects.

    own holds each row's coefficients on car i's inputs, rhs its share of the rest (half
    for a car pair, all of it for an obstacle); k = min(NEIGHBOURS, N - 1 + M).
    """
    n = world.n_agents
    k = min(NEIGHBOURS, n - 1 + world.n_obstacles)
    if k == 0:
        return jnp.zeros((n, 0, 2)), jnp.zeros((n, 0))
    hood = nearest(world, state, k)

    def one(i: Array, js: Array) -> tuple[Array, Array]:
        own, _, drift = jax.vmap(lambda j: _pair_terms(world, state, alpha, i, j))(js)
        return own, jnp.where(js < n, 0.5, 1.0) * drift

    return jax.vmap(one)(jnp.arange(n), hood)


def decentral_solution(world: CarWorld, state: CarState, u_ref: Array, alpha: float) -> QPSolution:
    """The decentralised QPs: car i's inputs, its k nearest neighbours, shared responsibility."""
    n = world.n_agents
    own, rhs = decentral_rows(world, state, alpha)
    k = rhs.shape[1]
    lower, upper = input_bounds(world, state)
    if k == 0:
        u = jnp.clip(u_ref, lower, upper)
        ok = jnp.ones(n, bool)
        return QPSolution(u, jnp.zeros(0), jnp.zeros((0, 2 * n)), jnp.zeros(0), ok, ok)
    u, slack, ok = jax.vmap(_qp)(u_ref, own, rhs, lower, upper)
    coeffs = jnp.zeros((n, k, n, 2)).at[jnp.arange(n), :, jnp.arange(n)].set(own)
    return QPSolution(
        u=u,
        slack=slack.ravel(),
        coeffs=coeffs.reshape(n * k, 2 * n),
        rhs=rhs.ravel(),
        solved=ok,
        feasible=ok & jnp.all(slack <= SLACK_TOLERANCE, axis=1),
    )


class CBFFilter(eqx.Module):
    """A CBF-QP safety filter: `actions, info = cbf(state, proposed)` (see the module).

    Attributes:
        world: The car world whose cars it filters (static).
        decentralised: One QP per car over its k nearest neighbours (`cbf-dec`), else one
            QP over every car (`cbf`, up to CENTRAL_MAX_AGENTS cars).
        alpha: The class-K gain of both CBF orders, in 1/s.
    """

    world: CarWorld = eqx.field(static=True)
    decentralised: bool = eqx.field(static=True)
    alpha: float = eqx.field(static=True)

    def __init__(
        self, world: CarWorld, decentralised: bool = False, alpha: float = DEFAULT_ALPHA
    ) -> None:
        if not isinstance(world, CarWorld):
            raise ValueError(f"world={world!r}: the CBF-QP filters need a mamps CarWorld.")
        if not (isinstance(alpha, int | float) and math.isfinite(alpha) and alpha > 0):
            raise ValueError(f"alpha={alpha!r} is invalid: it must be a finite number > 0.")
        if not decentralised and world.n_agents > CENTRAL_MAX_AGENTS:
            raise ValueError(
                f"method='cbf' solves one QP over all cars and supports N <= "
                f"{CENTRAL_MAX_AGENTS}; this world has N={world.n_agents}. Use 'cbf-dec'."
            )
        self.world = world
        self.decentralised = bool(decentralised)
        self.alpha = float(alpha)

    def reference(self, proposed: Array) -> Array:
        """u_ref (N, 2): the proposal's inputs (`to_inputs`), braking for a non-finite one."""
        proposed, finite = prepare(self.world, proposed)
        brake = jnp.stack([-jnp.ones(self.world.n_agents), jnp.zeros(self.world.n_agents)], -1)
        return jnp.where(finite[:, None], to_inputs(self.world, proposed), brake)

    def solution(self, state: CarState, proposed: Array) -> QPSolution:
        """The QP's solution for `proposed` at `state` (what `__call__` executes)."""
        solve = decentral_solution if self.decentralised else central_solution
        return solve(self.world, state, self.reference(proposed), self.alpha)

    def qps(self, state: CarState, proposed: Array) -> QPData:
        """The QPs that `solution` solves, stacked: one (`cbf`) or one per car (`cbf-dec`).

        For comparing solvers on the same problems (benchmarks/qp_solvers.py).
        """
        u_ref = self.reference(proposed)
        lower, upper = input_bounds(self.world, state)
        if self.decentralised:
            own, rhs = decentral_rows(self.world, state, self.alpha)
            return jax.vmap(qp_data)(u_ref, own, rhs, lower, upper)
        coeffs, rhs = central_rows(self.world, state, self.alpha)
        qp = qp_data(u_ref.ravel(), coeffs, rhs, lower.ravel(), upper.ravel())
        return QPData(*(a[None] for a in qp))

    def __call__(self, state: CarState, proposed: Array) -> tuple[Array, FilterInfo]:
        """The filtered actions (N, 2) for `proposed` at `state`, and what the QP did."""
        sol = self.solution(state, proposed)
        brake = jnp.stack([-jnp.ones(self.world.n_agents), jnp.zeros(self.world.n_agents)], -1)
        u = jnp.where(sol.solved[:, None], sol.u, brake)
        actions = to_actions(self.world, u)
        return actions, FilterInfo(
            use_learned=executed_as_proposed(self.world, state, proposed, actions),
            certified=jnp.all(sol.feasible),
            iterations=jnp.asarray(self.world.n_agents if self.decentralised else 1, jnp.int32),
            feasible=sol.feasible,
        )
