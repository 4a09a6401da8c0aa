"""The CBF-QP filters' QPs solved by qpax (the library's solver), OSQP and proxsuite.

The same QPs (`CBFFilter.qps`: the slack-relaxed CBF-QP of each decision, one for `cbf`, one
per car for `cbf-dec`) on mid-episode states of unshielded goal episodes at the 4A4O density
(`filters.mid_episode_states`, the states of benchmarks/filters.py): `cbf` and `cbf-dec` at
N = 4, `cbf-dec` at N = 256. Each solver's tolerance is the library's (1e-4).

- qpax: `mamps.filters.cbf.solve_qp` jitted, one call per decision (a decision's QPs in one
  batched solve, as the filter runs them), on the host CPU;
- OSQP and proxsuite (dense): one QP at a time from NumPy, each timed from the arrays to
  the solution (OSQP's sparse matrices and setup, proxsuite's init, then the solve).

Per row: median time per decision (host solvers: the sum over its QPs) and per QP (qpax: a
decision's time over its QPs), the ratio to qpax per QP, the fraction of QPs the solver
failed (its x not finite or missing a row by more than 1e-3), and on the QPs with an active
row (where the clipped proposal breaks a row: the others' solution is the clipped proposal,
which the filter executes without asking the solver) that it and a tight reference
(proxsuite at 1e-9) solved: the fraction with an excess cost above 1e-3 (relative to
max(1, |cost|)), the largest excess cost, the largest error in the inputs u, and the
fraction with u within 2e-3 (the tolerance of `executed_as_proposed`). qpax's interior-point
iterate stays up to about 1e-2 inside active bounds; the filter replaces the inputs of a
car in no active row by its clipped proposal (`mamps.filters.cbf`), which this table does
not do. Needs the dev extra (osqp,
proxsuite).

    .venv/bin/python benchmarks/qp_solvers.py [--samples 50] [--large-samples 4]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import jax
import numpy as np
import osqp
import proxsuite
import scipy.sparse as sp

import mamps
from filters import mid_episode_states
from mamps.cars import CarWorld
from mamps.compare import large_world
from mamps.filters import CBFFilter
from mamps.filters.cbf import SOLVER_TOLERANCE, QPData, solve_qp

PRIMAL_INFEASIBLE = 1e-8
"""proxsuite's primal infeasibility tolerance: at its default (1e-4) it calls some of these
QPs (always feasible, through the slacks) infeasible."""
FAILED = 1e-3
"""A solution that misses a row by more than this, or is not finite, is a failure (the
library's SOLVED_TOLERANCE)."""

Solver = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float], np.ndarray]


def osqp_solve(q_diag: np.ndarray, q_lin: np.ndarray, g: np.ndarray, h: np.ndarray, tol: float):
    """x of one QP by OSQP (from the arrays: sparse matrices, setup, solve)."""
    prob = osqp.OSQP()
    prob.setup(
        sp.diags(q_diag, format="csc"),
        q_lin,
        sp.csc_matrix(g),
        np.full(len(h), -np.inf),
        h,
        eps_abs=tol,
        eps_rel=tol,
        polish=True,
        verbose=False,
    )
    return prob.solve().x


def proxsuite_solve(
    q_diag: np.ndarray, q_lin: np.ndarray, g: np.ndarray, h: np.ndarray, tol: float
):
    """x of one QP by proxsuite's dense ProxQP (from the arrays: init, solve)."""
    qp = proxsuite.proxqp.dense.QP(len(q_lin), 0, len(h))
    qp.settings.eps_abs = tol
    qp.settings.eps_rel = 0.0
    qp.settings.eps_primal_inf = PRIMAL_INFEASIBLE
    qp.settings.verbose = False
    qp.init(np.diag(q_diag), q_lin, None, None, g, np.full(len(h), -1e20), h)
    qp.solve()
    if qp.results.info.status != proxsuite.proxqp.PROXQP_SOLVED:
        return np.full(len(q_lin), np.nan)
    return qp.results.x


def host_times(solver: Solver, qps: list[tuple[np.ndarray, ...]], tol: float):
    """(solutions, seconds per QP) of `solver` on each QP, one at a time."""
    xs, seconds = [], []
    for qp in qps:
        t0 = time.perf_counter()
        xs.append(np.asarray(solver(*qp, tol), np.float64))
        seconds.append(time.perf_counter() - t0)
    return xs, np.asarray(seconds)


def qpax_times(decisions: QPData) -> tuple[list[np.ndarray], np.ndarray]:
    """(solutions, seconds per decision) of the jitted qpax solve, one decision per call."""
    solve = jax.jit(solve_qp)
    count = decisions.q_lin.shape[0]
    one = [jax.tree.map(lambda a, i=i: a[i], decisions) for i in range(count)]
    for qp in one[:10]:
        jax.block_until_ready(solve(qp))
    xs, seconds = [], []
    for qp in one:
        t0 = time.perf_counter()
        x = jax.block_until_ready(solve(qp))
        seconds.append(time.perf_counter() - t0)
        xs += list(np.asarray(x, np.float64))
    return xs, np.asarray(seconds)


def main() -> None:
    """Print one row per (N, method, solver)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=50, help="decisions at N = 4")
    parser.add_argument("--large-samples", type=int, default=4, help="decisions at N = 256")
    args = parser.parse_args()
    mamps.configure_cpu()
    tol = SOLVER_TOLERANCE
    print(
        "| N | method | QPs / decision | solver | median us / decision | median us / QP | "
        "per QP / qpax | failed | cost gap > 1e-3 | max cost gap | max abs u error | "
        "u within 2e-3 |\n|---|---|---|---|---|---|---|---|---|---|---|---|"
    )
    cases = [
        (CarWorld(n_agents=4, n_obstacles=4), "cbf", args.samples),
        (CarWorld(n_agents=4, n_obstacles=4), "cbf-dec", args.samples),
        (large_world(256), "cbf-dec", args.large_samples),
    ]
    for world, method, samples in (c for c in cases if c[2] > 0):
        filt = CBFFilter(world, decentralised=method == "cbf-dec")
        states, proposed = mid_episode_states(world, samples)
        decisions = jax.jit(jax.vmap(filt.qps))(states, proposed)
        per = decisions.q_lin.shape[1]
        flat = [np.asarray(a, np.float64).reshape(-1, *a.shape[2:]) for a in decisions]
        qps = list(zip(*flat, strict=True))
        n_u = 2 * (world.n_agents if method == "cbf" else 1)
        reference, _ = host_times(proxsuite_solve, qps, 1e-9)
        x_qpax, t_qpax = qpax_times(decisions)
        x_osqp, t_osqp = host_times(osqp_solve, qps, tol)
        x_prox, t_prox = host_times(proxsuite_solve, qps, tol)
        base = np.median(t_qpax) / per
        rows = [
            ("qpax", x_qpax, np.median(t_qpax), np.median(t_qpax) / per),
            ("osqp", x_osqp, np.median(t_osqp.reshape(-1, per).sum(1)), np.median(t_osqp)),
            ("proxsuite", x_prox, np.median(t_prox.reshape(-1, per).sum(1)), np.median(t_prox)),
        ]
        known = [not failed(qp, r) for qp, r in zip(qps, reference, strict=True)]
        hard = [not trivial(qp, n_u) for qp in qps]
        for name, xs, decision, one in rows:
            fails = np.asarray([failed(qp, x) for qp, x in zip(qps, xs, strict=True)])
            pairs = [
                (qp, x, r)
                for qp, x, r, ok, bad, h in zip(qps, xs, reference, known, fails, hard, strict=True)
                if ok and h and not bad
            ]
            gaps = np.asarray([objective(qp, x) - objective(qp, r) for qp, x, r in pairs])
            errors = np.asarray([np.max(np.abs(x[:n_u] - r[:n_u])) for _, x, r in pairs])
            print(
                f"| {world.n_agents} | {method} | {per} | {name} | {decision * 1e6:.0f} | "
                f"{one * 1e6:.1f} | {one / base:.2f} | {fails.mean():.3f} | "
                f"{np.mean(gaps > 1e-3):.3f} | {gaps.max():.1e} | {errors.max():.1e} | "
                f"{np.mean(errors <= 2e-3):.3f} |",
                flush=True,
            )
        print(
            f"{world.n_agents} {method}: {len(qps)} QPs, {np.mean(hard):.3f} of them with an "
            f"active row; the reference (proxsuite at 1e-9) solved {np.mean(known):.3f}"
        )


def failed(qp: tuple[np.ndarray, ...], x: np.ndarray) -> bool:
    """x is not finite or misses a row of `qp` by more than FAILED."""
    _, _, g, h = qp
    return not (np.all(np.isfinite(x)) and np.max(g @ x - h) <= FAILED)


def trivial(qp: tuple[np.ndarray, ...], n_u: int) -> bool:
    """The clipped u_ref with no slack meets every row: it is the solution (no row active).

    The filter executes it without the solver (`mamps.filters.cbf`).
    """
    _, q_lin, g, h = qp
    rows = len(q_lin) - n_u
    upper, lower = h[rows : rows + n_u], -h[rows + n_u : rows + 2 * n_u]
    x = np.concatenate([np.clip(-q_lin[:n_u], lower, upper), np.zeros(rows)])
    return bool(np.max(g @ x - h) <= 0)


def objective(qp: tuple[np.ndarray, ...], x: np.ndarray) -> float:
    """The QP's cost at x, relative to max(1, |cost|) at x."""
    q_diag, q_lin, _, _ = qp
    value = 0.5 * x @ (q_diag * x) + q_lin @ x
    return float(value / max(1.0, abs(value)))


if __name__ == "__main__":
    main()
