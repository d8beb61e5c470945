"""The mean part: an equality-constrained QP in (v_k, μ_k), by OSQP."""

from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp

from ocp.control.covariance_steering.problem import CovarianceSteeringProblem
from ocp.core.report import SolverReport


@dataclass(frozen=True)
class MeanSolution:
    """The mean part of covariance steering: OSQP's feed-forward, the means it gives and their cost."""

    feedforward: np.ndarray  # (N, m): v_k
    means: np.ndarray  # (N+1, n)
    cost: float
    status: str
    iterations: int
    seconds: float
    cached: bool = False  # the OSQP setup of this structure was reused (updated with the data)

    @property
    def report(self) -> SolverReport:
        """The solve in the shared vocabulary (:mod:`ocp.core.report`)."""
        return SolverReport.of("osqp", self.status, self.iterations, self.seconds)


def mean_qp(problem: CovarianceSteeringProblem) -> tuple[sp.csc_matrix, sp.csc_matrix, np.ndarray]:
    """The QP's data: variables ``z = [v_0, μ_1, v_1, μ_2, …, v_{N−1}, μ_N]``; ``P``, equality
    matrix ``E`` and right-hand side ``e`` (``E z = e``). The sparsity pattern depends on the
    structure alone (N, n, m, whether Q is given), zeros of the data included, so that one OSQP
    setup serves every problem of that structure (:func:`solve_mean`)."""
    N, n, m = problem.steps, problem.n, problem.m
    Q = problem.state_weight
    size = N * (m + n)
    rows: list[np.ndarray] = []
    cols: list[np.ndarray] = []
    vals: list[np.ndarray] = []

    def block(r0: int, c0: int, M: np.ndarray) -> None:
        r, c = np.indices(M.shape)
        rows.append((r0 + r).ravel())
        cols.append((c0 + c).ravel())
        vals.append(np.asarray(M, float).ravel())

    def identity(r0: int, c0: int) -> None:  # its diagonal only: no data can fill the rest
        rows.append(r0 + np.arange(n))
        cols.append(c0 + np.arange(n))
        vals.append(np.ones(n))

    for k in range(N):
        at = k * (m + n)
        block(at, at, problem.R)
        # μ_{k+1}'s block, zero without Q and for μ_N (which carries no cost), stored all the same:
        # the pattern the solver had before it was cached. The pattern matters at eps 1e-10:
        # storing the identity blocks' zeros too made a random unstable chain (tests) end
        # "solved inaccurate" after 100 000 iterations instead of "solved" after 3 500.
        block(at + m, at + m, Q if (Q is not None and k < N - 1) else np.zeros((n, n)))
    P = _csc(rows, cols, vals, size, size)
    rows, cols, vals = [], [], []
    e = []
    for k, s in enumerate(problem.systems):
        v_at = k * (m + n)
        block(k * n, v_at, -s.B)
        identity(k * n, v_at + m)  # μ_{k+1}
        if k == 0:
            e.append(s.A @ problem.initial_mean)
        else:
            block(k * n, (k - 1) * (m + n) + m, -s.A)
            e.append(np.zeros(n))
    identity(N * n, size - n)
    e.append(problem.target_mean)
    return P, _csc(rows, cols, vals, (N + 1) * n, size), np.concatenate(e)


def _csc(rows: list, cols: list, vals: list, shape0: int, shape1: int) -> sp.csc_matrix:
    """A CSC matrix keeping explicit zeros (the pattern is the structure's, not the data's)."""
    r, c, v = np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)
    order = np.lexsort((r, c))  # column-major, rows ascending: CSC order, no duplicates
    r, c, v = r[order], c[order], v[order]
    indptr = np.searchsorted(c, np.arange(shape1 + 1))
    return sp.csc_matrix((v, r, indptr), shape=(shape0, shape1))


def _upper(P: sp.csc_matrix) -> sp.csc_matrix:
    """The upper triangle OSQP takes, explicit zeros kept."""
    coo = P.tocoo()
    keep = coo.row <= coo.col
    return _csc([coo.row[keep]], [coo.col[keep]], [coo.data[keep]], P.shape[0], P.shape[1])


#: OSQP set up once per structure and updated with each problem's data, as osqp-python intends
#: (``OSQP.update``: same sparsity, new values); a few structures per worker
_SOLVERS: OrderedDict[tuple, osqp.OSQP] = OrderedDict()
_MAX_SOLVERS = 8
SETTINGS = {
    "eps_abs": 1e-10,
    "eps_rel": 1e-10,
    "polishing": True,
    "max_iter": 100_000,
    "verbose": False,
    "warm_starting": False,
}


def _solver(
    problem: CovarianceSteeringProblem, P: sp.csc_matrix, E: sp.csc_matrix, e: np.ndarray
) -> tuple[osqp.OSQP, bool]:
    """The OSQP solver of this problem's structure, set up with its data; whether it was cached."""
    key = (problem.steps, problem.n, problem.m, problem.state_weight is not None)
    upper = _upper(P)
    solver = _SOLVERS.get(key)
    if solver is not None:
        _SOLVERS.move_to_end(key)
        solver.update(Px=upper.data, Ax=E.data, l=e, u=e)
        return solver, True
    solver = osqp.OSQP()
    solver.setup(P=upper, q=np.zeros(P.shape[0]), A=E, l=e, u=e, **SETTINGS)
    _SOLVERS[key] = solver
    while len(_SOLVERS) > _MAX_SOLVERS:
        _SOLVERS.popitem(last=False)
    return solver, False


def solve_mean(problem: CovarianceSteeringProblem) -> MeanSolution:
    r"""The mean part of covariance steering: the equality-constrained QP in the feedforwards.

    .. math:: \min_v \sum_k v_k^\top R v_k + \mu_k^\top Q \mu_k \quad\text{s.t.}\quad
              \mu_{k+1} = A_k\mu_k + B_k v_k,\ \mu_0 = \mu_i,\ \mu_N = \mu_f,

    solved by OSQP (polished); the mean and the covariance separate when there are no chance
    constraints (Bakolas 2018; Chen, Georgiou & Pavon 2016).

    Parameters
    ----------
    problem : CovarianceSteeringProblem
        N steps, state dimension n, input dimension m.

    Returns
    -------
    MeanSolution
        ``feedforward`` (N, m), ``means`` (N+1, n), the cost, and OSQP's report.
    """
    N, n, m = problem.steps, problem.n, problem.m
    P, E, e = mean_qp(problem)
    t0 = time.perf_counter()
    solver, cached = _solver(problem, P, E, e)
    res = solver.solve(raise_error=False)  # the status is reported, not raised
    seconds = time.perf_counter() - t0
    z = np.asarray(res.x, dtype=float)
    blocks = z.reshape(N, m + n)
    v, mu = blocks[:, :m], blocks[:, m:]
    means = np.vstack([problem.initial_mean, mu])
    Qm = problem.state_weight
    cost = float(np.einsum("ki,ij,kj->", v, problem.R, v))
    if Qm is not None:
        cost += float(np.einsum("ki,ij,kj->", means[:-1], Qm, means[:-1]))
    return MeanSolution(v, means, cost, str(res.info.status), int(res.info.iter), seconds, cached)
