"""Independent references for tests and benchmarks, never used by the service: the convex
relaxation of covariance steering as an SDP (cvxpy + Clarabel, of the dev extra) and the exact
discrete W₂² of two grid densities and of a grid map's push-forward to its target (POT's
network simplex)."""

from __future__ import annotations

import time
from typing import Any, NamedTuple

import numpy as np


def _relaxation(problem):
    """The lossless convex relaxation's variables, constraints and cost (see :func:`covariance_sdp`)."""
    import cvxpy as cp

    cost: Any = 0
    N, n, m = problem.steps, problem.n, problem.m
    S = [cp.Variable((n, n), symmetric=True) for _ in range(N + 1)]
    U = [cp.Variable((m, n)) for _ in range(N)]
    Y = [cp.Variable((m, m), symmetric=True) for _ in range(N)]

    def sym_eq(E):  # a symmetric equality, once per entry: n² rows would be rank deficient
        return [cp.diag(E) == 0, cp.upper_tri(E) == 0]

    cons = sym_eq(S[0] - problem.initial_cov)
    for k, s in enumerate(problem.systems):
        cons.append(cp.bmat([[S[k], U[k].T], [U[k], Y[k]]]) >> 0)
        cons += sym_eq(
            S[k + 1]
            - (s.A @ S[k] @ s.A.T + s.B @ U[k] @ s.A.T + s.A @ U[k].T @ s.B.T + s.B @ Y[k] @ s.B.T + s.D @ s.D.T)
        )
        cost += cp.trace(problem.R @ Y[k])
        if problem.state_weight is not None:
            cost += cp.trace(problem.state_weight @ S[k])
    if problem.terminal == "exact":
        cons += sym_eq(S[N] - problem.target_cov)
    else:
        cons.append(problem.target_cov - S[N] >> 0)
    return S, U, Y, cons, cost


def _clarabel(prob, accuracy: float) -> None:
    import cvxpy as cp

    tolerances = (accuracy, 100 * accuracy)  # relax once if Clarabel stalls
    for tol in tolerances:
        try:
            prob.solve(solver=cp.CLARABEL, tol_gap_abs=tol, tol_gap_rel=tol, tol_feas=tol, max_iter=400)
            return
        except cp.error.SolverError:
            if tol == tolerances[-1]:
                raise


class SDPSolution(NamedTuple):
    cost: float  # the covariance cost
    gains: np.ndarray  # K_k = U_k Σ_k⁻¹, (N, m, n)
    seconds: float  # cvxpy's and Clarabel's
    status: str
    solve_seconds: float | None  # Clarabel's own
    covariances: np.ndarray  # Σ_k, (N + 1, n, n)
    cross: np.ndarray  # U_k = K_k Σ_k, (N, m, n)


def covariance_sdp(problem, accuracy: float = 1e-10) -> SDPSolution:
    """The lossless convex relaxation (Liu, Rapakoulias & Tsiotras 2022), by cvxpy + Clarabel.

    Variables Σ_k, U_k = K_k Σ_k, Y_k ⪰ U_k Σ_k⁻¹ U_kᵀ (as [[Σ, Uᵀ], [U, Y]] ⪰ 0);
    Σ_{k+1} = AΣAᵀ + BUAᵀ + AUᵀBᵀ + BYBᵀ + DDᵀ; cost Σ tr(R Y_k) + tr(Q Σ_k). Σ_k and U_k are
    as accurate as Clarabel's tolerance; the gains U_k Σ_k⁻¹ lose up to cond(Σ_k) of that."""
    import cvxpy as cp

    S, U, _, cons, cost = _relaxation(problem)
    prob = cp.Problem(cp.Minimize(cost), cons)
    t0 = time.perf_counter()
    _clarabel(prob, accuracy)
    seconds = time.perf_counter() - t0
    covariances = np.stack([np.asarray(S[k].value) for k in range(problem.steps + 1)])
    cross = np.stack([np.asarray(U[k].value) for k in range(problem.steps)])
    gains = np.stack([cross[k] @ np.linalg.inv(covariances[k]) for k in range(problem.steps)])
    return SDPSolution(float(prob.value), gains, seconds, prob.status, prob.solver_stats.solve_time, covariances, cross)


def chance_steering_sdp(problem, start, iterations: int = 40, accuracy: float = 1e-9) -> tuple[float, float, int]:
    """The chance-constrained optimum's cost by the iterated convex relaxation: the lossless
    relaxation of :func:`covariance_sdp` with the mean (μ_k, v_k) beside it, each constraint's
    concave q√(aᵀSa) replaced by its tangent at the last iterate's S (S = Σ_k for a state
    constraint, Y_k ⪰ K_kΣ_kK_kᵀ for an input one) — an upper bound of √, so each convex
    problem is an inner approximation and every iterate feasible — iterated until the cost
    settles. ``start``: a result (gains, covariances) whose spreads begin the iteration. No
    state cost. Returns (cost, Clarabel's seconds in all, iterations)."""
    import cvxpy as cp

    assert problem.state_weight is None
    N, n, m, R = problem.steps, problem.n, problem.m, problem.R
    Sig, _, Y, cons, cost = _relaxation(problem)
    mu = [cp.Variable(n) for _ in range(N + 1)]
    v = [cp.Variable(m) for _ in range(N)]
    cons += [mu[0] == problem.initial_mean, mu[N] == problem.target_mean]
    for k, s in enumerate(problem.systems):
        cons.append(mu[k + 1] == s.A @ mu[k] + s.B @ v[k])
        cost += cp.quad_form(v[k], R)
    spreads = {}
    for i, c in enumerate(problem.chance_constraints):
        for k in c.steps:
            S = start.covariances[k] if c.on == "state" else start.gains[k] @ start.covariances[k] @ start.gains[k].T
            spreads[i, k] = max(float(c.a @ S @ c.a), 1e-8)
    last, seconds, value, done = np.inf, 0.0, np.inf, 0
    for _ in range(iterations):
        done += 1
        chance = []
        for i, c in enumerate(problem.chance_constraints):
            for k in c.steps:
                x = spreads[i, k]
                mean, spread = (c.a @ mu[k], c.a @ Sig[k] @ c.a) if c.on == "state" else (c.a @ v[k], c.a @ Y[k] @ c.a)
                chance.append(mean + c.quantile * (np.sqrt(x) + (spread - x) / (2 * np.sqrt(x))) <= c.b)
        prob = cp.Problem(cp.Minimize(cost), cons + chance)
        _clarabel(prob, accuracy)
        value = float(prob.value)
        seconds += float(prob.solver_stats.solve_time or 0.0)
        for i, c in enumerate(problem.chance_constraints):
            for k in c.steps:
                S = Sig[k].value if c.on == "state" else Y[k].value
                spreads[i, k] = max(float(c.a @ S @ c.a), 1e-12)
        if abs(last - value) <= 1e-10 * abs(value):
            break
        last = value
    return value, seconds, done


def grid_lp(grid, a: np.ndarray, b: np.ndarray) -> float:
    """Exact discrete W₂² between two densities on ``grid`` as masses on the cell centres — of
    the cells with mass above 1e-12 of the largest: a Gaussian's far tail (10⁻³⁰ a cell) changes
    W₂² by at most its share of the mass times the box's squared diameter (checked below 1e-9
    of W₂², or 1e-11) and made the LP 6× larger (translate at 64²: 32 s against 5 s)."""
    import ot

    x = grid.centres
    p, q = a.ravel() / a.sum(), b.ravel() / b.sum()
    keep_p, keep_q = p > 1e-12 * p.max(), q > 1e-12 * q.max()
    dropped = max(p[~keep_p].sum(), q[~keep_q].sum())
    value = float(
        ot.emd2(
            p[keep_p] / p[keep_p].sum(), q[keep_q] / q[keep_q].sum(), ot.dist(x[keep_p], x[keep_q]), numItermax=10**8
        )
    )
    diameter_sq = float(np.sum((np.asarray(grid.upper) - np.asarray(grid.lower)) ** 2))
    # (at most 1e-9 of W², or 1e-11 absolutely: below any test's tolerance of a W² that small)
    assert dropped * diameter_sq <= max(1e-9 * value, 1e-11), "the dropped tails would move the reference"
    return value


def pushforward_lp(problem, images: np.ndarray) -> float:
    """Exact W₂² between a grid map's push-forward — each cell's mass of ``problem.source`` at its
    image (``images`` (d, *shape)) — and ``problem.target`` on the cell centres."""
    import ot

    g = problem.grid
    a, b = problem.source.ravel() * g.cell_volume, problem.target.ravel() * g.cell_volume
    keep = a > 0
    moved = images.reshape(g.dim, -1).T[keep]
    return float(ot.emd2(a[keep], b, ot.dist(moved, g.centres), numItermax=10**8))


def piecewise_constant_w2_1d(edges: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Exact W₂² between two densities constant on each cell of the 1-D cells ``edges`` (n + 1
    increasing), given by their values (or masses) per cell: ∫₀¹ (Q_a − Q_b)² dt of the quantile
    functions, which are linear between the union of the cumulative masses — two-point Gauss on
    each piece is exact, and evaluates Q inside the pieces only (Q jumps over empty cells)."""
    edges = np.asarray(edges, float)
    masses = [np.asarray(m, float) / np.sum(m) for m in (a, b)]
    cdfs = [np.concatenate([[0.0], np.cumsum(m)]) for m in masses]
    for c in cdfs:
        c[-1] = 1.0
    t = np.unique(np.concatenate(cdfs))
    lo, hi = t[:-1], t[1:]
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    nodes = np.concatenate([mid - half / np.sqrt(3), mid + half / np.sqrt(3)])

    def quantile(m, c, s):
        i = np.clip(np.searchsorted(c, s, side="right") - 1, 0, len(m) - 1)
        return edges[i] + (s - c[i]) / np.where(m[i] > 0, m[i], 1.0) * (edges[i + 1] - edges[i])

    diff = quantile(masses[0], cdfs[0], nodes) - quantile(masses[1], cdfs[1], nodes)
    return float(np.sum(np.concatenate([half, half]) * diff**2))
