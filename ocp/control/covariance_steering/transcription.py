"""The covariance part as an NLP in Cholesky factors (Σ_k = L_kL_kᵀ, W_k = K_kL_k), built
symbolically in CasADi once per structure and solved by IPOPT."""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import casadi as ca
import numpy as np

from ocp.control.covariance_steering.passes import Pass
from ocp.control.covariance_steering.problem import CovarianceSteeringProblem, Terminal
from ocp.core.ipopt_watch import SILENT, IterationWatch

IPOPT_TOLERANCE = 1e-10


def _tril_count(n: int) -> int:
    return n * (n + 1) // 2


def _tril_to_matrix(vec, n: int):
    """A lower-triangular symbolic matrix from its n(n+1)/2 entries (column-major)."""
    out = ca.SX.zeros(n, n)
    idx = 0
    for j in range(n):
        for i in range(j, n):
            out[i, j] = vec[idx]
            idx += 1
    return out


def _tril_entries(M, n: int):
    return ca.vertcat(*[M[i, j] for j in range(n) for i in range(j, n)])


def _tril_index(n: int) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of the lower triangle in column-major order, as ``_tril_entries`` lists it."""
    cols, rows = np.triu_indices(n)
    return rows, cols


def _tril_np(M: np.ndarray) -> np.ndarray:
    return M[_tril_index(M.shape[0])]


def _tril_from_np(vec: np.ndarray, n: int) -> np.ndarray:
    out = np.zeros((n, n))
    out[_tril_index(n)] = vec
    return out


@dataclass(frozen=True)
class _Built:
    solver: ca.Function
    watch: IterationWatch  # its deadline is the per-call time limit
    build_seconds: float


@lru_cache(maxsize=32)
def build(n: int, m: int, p: int, N: int, terminal: Terminal, state_cost: bool) -> _Built:
    """The NLP for one structure, data as parameters.

    Decision vector per step k: ``W_k`` (m×n) and, for k < N−1, the lower triangle of
    ``L_{k+1}``; then the slack factor ``S`` for a bounded terminal: a banded KKT system.
    (Explicit ``Φ_k = A_k L_k + B_k W_k`` variables make the Jacobian sparser but the KKT
    factorisation slower: measured 0.98 s against 0.70 s at n = 8, N = 80.)
    """
    t0 = time.perf_counter()
    t = _tril_count(n)
    params: list = []
    z: list = []
    g: list = []
    cost: ca.SX = ca.SX(0)
    L0 = _tril_to_matrix(ca.SX.sym("l0", t), n)
    target = ca.SX.sym("target", t)
    rc, qc = ca.SX.sym("rc", m, m), ca.SX.sym("qc", n, n)
    Sf = _tril_to_matrix(target, n)
    Sf = Sf + Sf.T - ca.diag(ca.diag(Sf))
    L = L0
    for k in range(N):
        A, B, D = ca.SX.sym(f"A{k}", n, n), ca.SX.sym(f"B{k}", n, m), ca.SX.sym(f"D{k}", n, p)
        params += [ca.vec(A), ca.vec(B), ca.vec(D)]
        w = ca.SX.sym(f"w{k}", m * n)
        W = ca.reshape(w, m, n)
        Phi = A @ L + B @ W
        z.append(w)
        cost += ca.sumsqr(rc @ W) + (ca.sumsqr(qc @ L) if state_cost else 0)
        reached = Phi @ Phi.T + D @ D.T
        if k < N - 1:
            l_next = ca.SX.sym(f"l{k + 1}", t)
            z.append(l_next)
            L = _tril_to_matrix(l_next, n)
            g.append(_tril_entries(reached - L @ L.T, n))
        elif terminal == "exact":
            g.append(_tril_entries(reached - Sf, n))
        else:
            s_ = ca.SX.sym("s", t)
            z.append(s_)
            S_ = _tril_to_matrix(s_, n)
            g.append(_tril_entries(reached + S_ @ S_.T - Sf, n))
    params += [_tril_entries(L0, n), target, ca.vec(rc), ca.vec(qc)]
    x, gg, pp = ca.vertcat(*z), ca.vertcat(*g), ca.vertcat(*params)
    watch = IterationWatch("covariance_steering_watch", x.numel(), gg.numel(), pp.numel())
    opts: dict[str, Any] = {
        **SILENT,
        "iteration_callback": watch,
        "ipopt.tol": IPOPT_TOLERANCE,
        "ipopt.constr_viol_tol": 1e-12,
        "ipopt.max_iter": 500,
    }
    solver = ca.nlpsol("covariance_steering", "ipopt", {"x": x, "p": pp, "f": cost, "g": gg}, opts)
    return _Built(solver, watch, time.perf_counter() - t0)


def _propagated_factors(problem: CovarianceSteeringProblem, gains) -> tuple[list[np.ndarray], np.ndarray]:
    parts, S = [], problem.initial_cov
    for k, (s, K) in enumerate(zip(problem.systems, gains, strict=True)):
        parts.append((K @ np.linalg.cholesky(S)).reshape(-1, order="F"))
        M = s.A + s.B @ K
        S = M @ S @ M.T + s.D @ s.D.T
        S = 0.5 * (S + S.T)
        if k < problem.steps - 1:
            parts.append(_tril_np(np.linalg.cholesky(S)))
    return parts, S


def initial_guess(problem: CovarianceSteeringProblem, terminal: Terminal, gains=None) -> np.ndarray:
    """Cholesky factors of a propagated closed loop: every stage constraint holds, only the
    terminal one is missed. Open loop (K = 0) when it stays bounded — 7 IPOPT iterations at
    n = 8, N = 80 against 15 from straight-line interpolated covariances and 18 from an LQR
    loop — else an LQR regulator (Q = I, P_N = I), which keeps unstable systems bounded."""
    n, m = problem.n, problem.m
    if gains is not None:
        parts, S = _propagated_factors(problem, gains)
    else:
        parts, S = _propagated_factors(problem, [np.zeros((m, n))] * problem.steps)
    if gains is None and not np.trace(S) < 1e6 * max(np.trace(problem.initial_cov), np.trace(problem.target_cov)):
        P, gains = np.eye(n), []
        for s in reversed(problem.systems):
            K = -np.linalg.solve(problem.R + s.B.T @ P @ s.B, s.B.T @ P @ s.A)
            M = s.A + s.B @ K
            P = M.T @ P @ M + K.T @ problem.R @ K + np.eye(n)
            P = 0.5 * (P + P.T)
            gains.append(K)
        parts, S = _propagated_factors(problem, gains[::-1])
    if terminal == "bounded":
        w, v = np.linalg.eigh(problem.target_cov - S)
        floor = 1e-3 * max(w.max(), np.trace(problem.target_cov) / n)
        parts.append(_tril_np(np.linalg.cholesky((v * np.clip(w, floor, None)) @ v.T)))
    return np.concatenate(parts)


def nlp_data(problem: CovarianceSteeringProblem) -> tuple[list[np.ndarray], np.ndarray, np.ndarray, np.ndarray]:
    """What the NLPs take as parameters: each step's (A, B, D) column-major, L₀ (Σ₀ = L₀L₀ᵀ),
    and rc, qc column-major (R = rcᵀrc, Q = qcᵀqc; qc = 0 without Q)."""
    n = problem.n
    L0 = np.linalg.cholesky(problem.initial_cov)
    rc = np.linalg.cholesky(problem.R).T
    qc = np.zeros((n, n))
    if problem.state_weight is not None:
        w_, v_ = np.linalg.eigh(problem.state_weight)
        qc = (v_ * np.sqrt(np.clip(w_, 0, None))).T
    systems = [
        np.concatenate([s.A.reshape(-1, order="F"), s.B.reshape(-1, order="F"), s.D.reshape(-1, order="F")])
        for s in problem.systems
    ]
    return systems, L0, rc.reshape(-1, order="F"), qc.reshape(-1, order="F")


def solve_nlp(problem: CovarianceSteeringProblem, terminal: Terminal, time_limit: float, start_gains=None) -> Pass:
    """One IPOPT solve, stopped after ``time_limit`` seconds (the build, if any, apart)."""
    N, n, m, p = problem.steps, problem.n, problem.m, problem.p
    t = _tril_count(n)
    misses = build.cache_info().misses  # not currsize: a full cache builds without growing
    built = build(n, m, p, N, terminal, problem.state_weight is not None)
    was_cached = build.cache_info().misses == misses
    systems, L0, rc, qc = nlp_data(problem)
    params = np.concatenate([*systems, _tril_np(L0), _tril_np(problem.target_cov), rc, qc])
    x0 = initial_guess(problem, terminal, start_gains)
    t0 = time.perf_counter()
    sol, stats = built.watch.solve(built.solver, time_limit, x0=x0, p=params, lbg=0, ubg=0)
    seconds = time.perf_counter() - t0
    z = np.asarray(sol["x"]).ravel()
    Ls, Ws, offset = [L0], [], 0  # unpack W_k and L_k, recover K_k = W_k L_k⁻¹
    for k in range(N):
        Ws.append(z[offset : offset + m * n].reshape(m, n, order="F"))
        offset += m * n
        if k < N - 1:
            Ls.append(_tril_from_np(z[offset : offset + t], n))
            offset += t
    gains = np.stack([np.linalg.solve(Ls[k].T, Ws[k].T).T for k in range(N)])
    terminal_multiplier = _tril_from_np(np.asarray(sol["lam_g"]).ravel()[-t:], n)
    Lam = 0.5 * (terminal_multiplier + terminal_multiplier.T)  # λ_ii = Λ_ii, λ_ij = 2Λ_ij (i > j)
    return Pass(
        gains=gains,
        multiplier=Lam,
        status=str(stats.get("return_status", "unknown")),
        success=bool(stats.get("success", False)),
        iterations=int(stats.get("iter_count", 0)),
        seconds=seconds,
        build_seconds=built.build_seconds,
        cached=was_cached,
    )
