r"""Multi-step covariance steering of a linear stochastic system between Gaussians.

The system :math:`x_{k+1} = A_k x_k + B_k u_k + D_k w_k`, :math:`w_k\sim\mathcal N(0, I)`,
:math:`x_0\sim\mathcal N(\mu_0,\Sigma_0)`, under the affine feedback
:math:`u_k = K_k(x_k-\mu_k) + v_k`, minimises

.. math:: J = \sum_{k=0}^{N-1} \mathbb E\,[u_k^\top R u_k + x_k^\top Q x_k]

subject to :math:`x_N\sim\mathcal N(\mu_f,\Sigma_f)` (``terminal="exact"``) or :math:`\mu_N=\mu_f`,
:math:`\Sigma_N\preceq\Sigma_f` (``"bounded"``). Without chance constraints the problem separates
(Goldshtein & Tsiotras 2017; Liu, Rapakoulias & Tsiotras 2022) into

* the **mean** part, an equality-constrained QP in :math:`(v_k, \mu_k)`:
  :math:`\min\sum v_k^\top R v_k + \mu_k^\top Q\mu_k` s.t. :math:`\mu_{k+1}=A_k\mu_k+B_kv_k`,
  :math:`\mu_N=\mu_f` — solved by OSQP (polished, so the equalities hold to rounding);
* the **covariance** part in :math:`(K_k, \Sigma_k)`:
  :math:`\min\sum\operatorname{tr}(RK_k\Sigma_kK_k^\top) + \operatorname{tr}(Q\Sigma_k)` s.t.
  :math:`\Sigma_{k+1}=(A_k+B_kK_k)\Sigma_k(A_k+B_kK_k)^\top+D_kD_k^\top`.

The covariance part is written with every :math:`\Sigma_k` PSD by construction: Cholesky
factors :math:`\Sigma_k = L_kL_k^\top` (lower triangular) and :math:`W_k = K_kL_k`, so that

.. math:: \operatorname{tr}(RK\Sigma K^\top)=\|R^{1/2}W\|_F^2, \qquad
          L_{k+1}L_{k+1}^\top = (A_kL_k+B_kW_k)(A_kL_k+B_kW_k)^\top + D_kD_k^\top,

a quadratic program with quadratic equality constraints, exactly equivalent to the original
(:math:`K_k = W_kL_k^{-1}` for :math:`\Sigma_k\succ0`), solved by IPOPT. The terminal step is
written against :math:`\Sigma_f` itself, and the bounded terminal through a PSD slack
:math:`\Sigma_f - \Sigma_N = S S^\top`. (A formulation with free symmetric :math:`\Sigma_k`
lets IPOPT wander to indefinite iterates and negative costs.) The NLP is built once per
structure — (n, m, p, N, terminal, state cost) — with all data as parameters, and cached
per process; the time limit is per call (:mod:`ocp.ipopt_watch`) and bounds the solves of
one call together.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property, lru_cache
from typing import Literal

import casadi as ca
import numpy as np
import osqp
import scipy.sparse as sp

from .errors import DomainError
from .ipopt_watch import SILENT, IterationWatch

Terminal = Literal["exact", "bounded"]

IPOPT_TOLERANCE = 1e-10
#: A relative duality gap at most this certifies the IPOPT solution as the global optimum.
CERTIFICATE_TOLERANCE = 1e-7
#: The terminal constraint, met to this relative to max(1, max|Σ_f|), makes a point feasible:
#: the duality gap certifies only feasible points (weak duality bounds feasible costs only).
TERMINAL_TOLERANCE = 1e-8


@dataclass(frozen=True)
class StochasticSystem:
    """``x⁺ = A x + B u + D w``; ``A`` (n, n), ``B`` (n, m), ``D`` (n, p), ``w ~ N(0, I_p)``."""

    A: np.ndarray
    B: np.ndarray
    D: np.ndarray


@dataclass(frozen=True)
class CovarianceSteeringProblem:
    """What to steer, with no reference to any solver. ``systems`` has one entry per step."""

    systems: tuple[StochasticSystem, ...]
    initial_mean: np.ndarray
    initial_cov: np.ndarray
    target_mean: np.ndarray
    target_cov: np.ndarray
    terminal: Terminal = "exact"
    control_weight: np.ndarray | None = None  # R ≻ 0, default I
    state_weight: np.ndarray | None = None  # Q ⪰ 0, default none

    @property
    def steps(self) -> int:
        return len(self.systems)

    @property
    def n(self) -> int:
        return int(self.initial_mean.shape[0])

    @property
    def m(self) -> int:
        return int(self.systems[0].B.shape[1])

    @property
    def p(self) -> int:
        return int(self.systems[0].D.shape[1])

    @property
    def R(self) -> np.ndarray:
        return np.eye(self.m) if self.control_weight is None else self.control_weight

    @cached_property
    def noise_covs(self) -> list[np.ndarray]:
        """D_k D_kᵀ per step, computed once (the dual passes use them every iteration)."""
        return [s.D @ s.D.T for s in self.systems]

    def last_step_slack(self) -> float:
        """λ_min(Σ_f − D_{N−1}D_{N−1}ᵀ): the last step's noise cannot be steered away, so an
        exact terminal needs this ≥ 0."""
        last = self.systems[-1].D
        return float(np.linalg.eigvalsh(self.target_cov - last @ last.T).min())

    def validate(self) -> None:
        """Refuse what the method cannot solve, saying why (raises :class:`DomainError`)."""
        n = self.n
        if np.linalg.eigvalsh(self.R).min() <= 1e-12 * max(1.0, np.abs(self.R).max()):
            raise DomainError("control_weight R must be positive definite", loc=("control_weight",))
        if self.state_weight is not None and np.linalg.eigvalsh(self.state_weight).min() < -1e-9 * max(
            1.0, np.abs(self.state_weight).max()
        ):
            raise DomainError("state_weight Q must be positive semidefinite", loc=("state_weight",))
        if np.linalg.eigvalsh(self.initial_cov).min() <= 1e-12 * max(1.0, np.abs(self.initial_cov).max()):
            raise DomainError(
                "the initial covariance must be positive definite: the feedback acts through its "
                "Cholesky factor (K = W L⁻¹)",
                loc=("initial", "cov"),
            )
        rank = np.linalg.matrix_rank(reachability_matrix(self.systems))
        if rank < n:
            raise DomainError(
                f"the system is not controllable in {self.steps} steps: the reachability matrix "
                f"[Φ(N,1)B_0 … B_(N−1)] has rank {rank} < n = {n}, so an arbitrary target density "
                "cannot be reached; add steps or inputs",
                loc=("steps",),
            )
        if self.terminal == "exact" and self.last_step_slack() < -1e-9 * max(1.0, np.abs(self.target_cov).max()):
            raise DomainError(
                "the target covariance is smaller than the noise of the last step (Σ_f − D Dᵀ is "
                'not PSD): no feedback reaches it exactly; use terminal "bounded" or a larger Σ_f',
                loc=("target", "cov"),
            )


def reachability_matrix(systems: Sequence[StochasticSystem]) -> np.ndarray:
    """``[Φ(N,1)B_0, Φ(N,2)B_1, …, B_{N−1}]`` with ``Φ(N,k) = A_{N−1}⋯A_k``."""
    blocks, phi = [], np.eye(systems[0].A.shape[0])
    for s in reversed(systems):
        blocks.append(phi @ s.B)
        phi = phi @ s.A
    return np.hstack(blocks[::-1])


# ---- mean part: an equality-constrained QP, by OSQP ------------------------------------------


@dataclass(frozen=True)
class MeanSolution:
    feedforward: np.ndarray  # (N, m): v_k
    means: np.ndarray  # (N+1, n)
    cost: float
    status: str
    iterations: int
    seconds: float


def mean_qp(problem: CovarianceSteeringProblem):
    """The QP's data: variables ``z = [v_0, μ_1, v_1, μ_2, …, v_{N−1}, μ_N]``; ``P``, equality
    matrix ``E`` and right-hand side ``e`` (``E z = e``)."""
    N, n, m = problem.steps, problem.n, problem.m
    Q = problem.state_weight
    blocks = []
    for k in range(N):
        blocks.append(problem.R)
        blocks.append(Q if (Q is not None and k < N - 1) else np.zeros((n, n)))  # μ_N carries no cost
    P = sp.block_diag(blocks, format="csc")
    size = N * (m + n)
    rows, e = [], []
    for k, s in enumerate(problem.systems):
        row = sp.lil_matrix((n, size))
        v_at = k * (m + n)
        row[:, v_at : v_at + m] = -s.B
        row[:, v_at + m : v_at + m + n] = np.eye(n)  # μ_{k+1}
        if k == 0:
            e.append(s.A @ problem.initial_mean)
        else:
            mu_at = (k - 1) * (m + n) + m
            row[:, mu_at : mu_at + n] = -s.A
            e.append(np.zeros(n))
        rows.append(row)
    last = sp.lil_matrix((n, size))
    last[:, size - n :] = np.eye(n)
    rows.append(last)
    e.append(problem.target_mean)
    return P, sp.vstack(rows, format="csc"), np.concatenate(e)


def solve_mean(problem: CovarianceSteeringProblem) -> MeanSolution:
    N, n, m = problem.steps, problem.n, problem.m
    P, E, e = mean_qp(problem)
    t0 = time.perf_counter()
    solver = osqp.OSQP()
    solver.setup(
        P=sp.triu(P, format="csc"),
        q=np.zeros(P.shape[0]),
        A=E,
        l=e,
        u=e,
        eps_abs=1e-10,
        eps_rel=1e-10,
        polishing=True,
        max_iter=100_000,
        verbose=False,
    )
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
    status = res.info.status
    return MeanSolution(v, means, cost, status, int(res.info.iter), seconds)


# ---- covariance part: an NLP in Cholesky factors, by IPOPT ----------------------------------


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


@dataclass(frozen=True)
class _Built:
    solver: ca.Function
    watch: IterationWatch  # its deadline is the per-call time limit
    build_seconds: float


@lru_cache(maxsize=32)
def _build(n: int, m: int, p: int, N: int, terminal: Terminal, state_cost: bool) -> _Built:
    """The NLP for one structure, data as parameters.

    Decision vector per step k: ``W_k`` (m×n) and, for k < N−1, the lower triangle of
    ``L_{k+1}``; then the slack factor ``S`` for a bounded terminal: a banded KKT system.
    (Explicit ``Φ_k = A_k L_k + B_k W_k`` variables make the Jacobian sparser but the KKT
    factorisation slower: measured 0.98 s against 0.70 s at n = 8, N = 80.)
    """
    t0 = time.perf_counter()
    t = _tril_count(n)
    params, z, g, cost = [], [], [], 0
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
    opts = {
        **SILENT,
        "iteration_callback": watch,
        "ipopt.tol": IPOPT_TOLERANCE,
        "ipopt.constr_viol_tol": 1e-12,
        "ipopt.max_iter": 500,
    }
    solver = ca.nlpsol("covariance_steering", "ipopt", {"x": x, "p": pp, "f": cost, "g": gg}, opts)
    return _Built(solver, watch, time.perf_counter() - t0)


@dataclass(frozen=True)
class CovarianceSolution:
    gains: np.ndarray  # (N, m, n)
    covariances: np.ndarray  # (N+1, n, n), propagated exactly with the gains
    cost: float
    status: str
    success: bool
    iterations: int
    seconds: float
    build_seconds: float
    cached: bool
    passes: int = 1  # a bounded terminal may take an exact pass and a slack pass
    duality_gap: float | None = None  # (cost − dual bound)/cost at IPOPT's multiplier; None: not dual feasible
    certified: bool = False  # the gap certifies a global optimum
    solver: str = "ipopt"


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


def _initial_guess(problem: CovarianceSteeringProblem, terminal: Terminal, gains=None) -> np.ndarray:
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


def _solve_nlp(problem: CovarianceSteeringProblem, terminal: Terminal, time_limit: float, start_gains=None):
    """One IPOPT solve, stopped after ``time_limit`` seconds (the build, if any, apart)."""
    N, n, m, p = problem.steps, problem.n, problem.m, problem.p
    t = _tril_count(n)
    misses = _build.cache_info().misses  # not currsize: a full cache builds without growing
    built = _build(n, m, p, N, terminal, problem.state_weight is not None)
    was_cached = _build.cache_info().misses == misses
    L0 = np.linalg.cholesky(problem.initial_cov)
    rc = np.linalg.cholesky(problem.R).T  # R = rcᵀ rc
    qc = np.zeros((n, n))
    if problem.state_weight is not None:
        w_, v_ = np.linalg.eigh(problem.state_weight)
        qc = (v_ * np.sqrt(np.clip(w_, 0, None))).T  # Q = qcᵀ qc
    params = np.concatenate(
        [
            np.concatenate([s.A.reshape(-1, order="F"), s.B.reshape(-1, order="F"), s.D.reshape(-1, order="F")])
            for s in problem.systems
        ]
        + [_tril_np(L0), _tril_np(problem.target_cov), rc.reshape(-1, order="F"), qc.reshape(-1, order="F")]
    )
    x0 = _initial_guess(problem, terminal, start_gains)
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
    return gains, stats, Lam, seconds, built.build_seconds, was_cached


@dataclass(frozen=True)
class _DualPoint:
    value: float  # g(Λ)
    gains: list[np.ndarray]  # K_k = −G_k⁻¹ B_kᵀ P_{k+1} A_k
    loops: list[np.ndarray]  # A_k + B_k K_k
    G_inv: list[np.ndarray]  # (R + B_kᵀ P_{k+1} B_k)⁻¹


def _dual_backward(problem: CovarianceSteeringProblem, Lam: np.ndarray) -> _DualPoint | None:
    """Backward Riccati from P_N = Λ; ``None`` outside the dual's domain (some G_k ⊁ 0).

    The Lagrange dual of the convex relaxation (dualising the covariance dynamics) is
    ``g(Λ) = tr(P_0 Σ_0) + Σ_k tr(P_{k+1} D_k D_kᵀ) − tr(Λ Σ_f)``, finite exactly when every
    ``G_k = R + B_kᵀ P_{k+1} B_k ≻ 0``; it is concave, a lower bound on every feasible cost,
    and its gradient is ``Σ_N(Λ) − Σ_f`` under the gains K_k."""
    N, Q = problem.steps, problem.state_weight
    P, value = Lam, -float(np.sum(Lam * problem.target_cov))
    gains, loops, G_inv = [None] * N, [None] * N, [None] * N
    for k in range(N - 1, -1, -1):
        s = problem.systems[k]
        G = problem.R + s.B.T @ P @ s.B
        if np.linalg.eigvalsh(0.5 * (G + G.T)).min() <= 0:
            return None
        G_inv[k] = np.linalg.inv(G)
        gains[k] = -G_inv[k] @ (s.B.T @ P @ s.A)
        loops[k] = s.A + s.B @ gains[k]
        value += float(np.sum(P * problem.noise_covs[k]))
        P = s.A.T @ P @ loops[k] + (Q if Q is not None else 0.0)
        P = 0.5 * (P + P.T)
    return _DualPoint(value + float(np.sum(P * problem.initial_cov)), gains, loops, G_inv)


def duality_gap(problem: CovarianceSteeringProblem, cost: float, Lam: np.ndarray) -> float | None:
    """``cost − g(Λ)`` relative to the cost: a certificate of global optimality when ≈ 0 and
    Λ is dual feasible (in the domain, and PSD for a bounded terminal); ``None`` otherwise."""
    point = _dual_backward(problem, Lam)
    if point is None or (
        problem.terminal == "bounded" and np.linalg.eigvalsh(Lam).min() < -1e-9 * max(1.0, np.abs(Lam).max())
    ):
        return None
    return (cost - point.value) / max(abs(cost), 1e-300)


def _dual_ascent(
    problem: CovarianceSteeringProblem, tolerance: float = 1e-11, max_iterations: int = 60, bounded: bool = False
):
    """Newton ascent on the concave dual g(Λ) of an exact terminal, from Λ = 0 (in its domain).

    The gradient is Σ_N(Λ) − Σ_f. The Hessian comes from exact sensitivities, for all
    n(n+1)/2 directions E at once: backward ``dP_k = M_kᵀ dP_{k+1} M_k`` (the gains are
    optimal in the inner minimisation, so their variation drops out of dP),
    ``dK_k = −G_k⁻¹ B_kᵀ dP_{k+1} M_k``, and forward
    ``dΣ_{k+1} = M dΣ_k Mᵀ + B dK Σ_k Mᵀ + (B dK Σ_k Mᵀ)ᵀ``. Steps backtrack to stay in the
    domain (every G_k ≻ 0) and ascend (Armijo). Returns (Λ, gains, iterations).

    ``bounded``: the dual of Σ_N ⪯ Σ_f has Λ ⪰ 0; it is kept by a log-det barrier,
    maximising g(Λ) + μ log det Λ for μ shrinking tenfold from a scale of g to 1e-12 of it
    (Λ ≻ 0 keeps every G_k ≻ 0, and Σ_N = Σ_f − μΛ⁻¹ ⪯ Σ_f: every iterate is feasible)."""
    n, N = problem.n, problem.steps
    rows, cols = _tril_index(n)
    t = len(rows)
    basis = np.zeros((t, n, n))
    basis[np.arange(t), rows, cols] = 1.0
    basis[np.arange(t), cols, rows] = 1.0
    weights = np.where(rows == cols, 1.0, 2.0)  # ⟨G, E_c⟩ = G_ij · (1 or 2)
    Bs = [s.B for s in problem.systems]
    DD = problem.noise_covs
    S0, Sf = problem.initial_cov, problem.target_cov

    def forward(loops):
        covs = [S0]
        for k in range(N):
            covs.append(loops[k] @ covs[-1] @ loops[k].T + DD[k])
        return covs

    scale = max(1.0, float(np.abs(Sf).max()))
    Lam = np.eye(n) if bounded else np.zeros((n, n))
    state = _dual_backward(problem, Lam)
    mu = 1e-2 * max(1.0, abs(state.value)) / n if bounded else 0.0
    mu_final = 1e-12 * max(1.0, abs(state.value))

    def merit(st, L):
        return st.value + (mu * float(np.linalg.slogdet(L)[1]) if bounded else 0.0)

    iterations = 0
    for iterations in range(1, max_iterations * (8 if bounded else 1) + 1):  # noqa: B007 (reported after the loop)
        loops, G_inv = state.loops, state.G_inv
        covs = forward(loops)
        grad = covs[-1] - Sf
        Lam_inv = np.linalg.inv(Lam) if bounded else None
        if bounded:
            grad = grad + mu * Lam_inv
        if np.abs(grad).max() <= tolerance * scale:
            if not bounded or mu <= mu_final:
                break
            mu = max(mu / 10, mu_final)
            continue
        g = grad[rows, cols] * weights
        dP, dK = basis.copy(), [None] * N
        for k in range(N - 1, -1, -1):
            dK[k] = -G_inv[k] @ (Bs[k].T @ dP @ loops[k])
            dP = loops[k].T @ dP @ loops[k]
        dS = np.zeros((t, n, n))
        for k in range(N):
            X = (Bs[k] @ dK[k]) @ (covs[k] @ loops[k].T)
            dS = loops[k] @ dS @ loops[k].T + X + X.transpose(0, 2, 1)
        if bounded:  # d(μΛ⁻¹)[E] = −μ Λ⁻¹ E Λ⁻¹
            dS = dS - mu * (Lam_inv @ basis @ Lam_inv)
        H = dS[:, rows, cols] * weights
        step = np.linalg.solve(0.5 * (H + H.T), -g)
        current = merit(state, Lam)
        a = 1.0
        while a > 1e-12:
            d = np.zeros((n, n))
            d[rows, cols] = a * step
            d = d + d.T - np.diag(np.diag(d))
            if bounded and np.linalg.eigvalsh(Lam + d).min() <= 0:
                a *= 0.5
                continue
            cand = _dual_backward(problem, Lam + d)
            if cand is not None and merit(cand, Lam + d) >= current + 1e-4 * a * float(g @ step) - 1e-13 * abs(current):
                break
            a *= 0.5
        else:
            break
        Lam, state = Lam + d, cand
    return Lam, np.stack(state.gains), iterations


def terminal_violation(
    problem: CovarianceSteeringProblem, final_cov: np.ndarray, terminal: Terminal | None = None
) -> float:
    """How far Σ_N misses the terminal constraint, relative to max(1, max|Σ_f|): the largest
    entry of |Σ_N − Σ_f| (exact), the most negative eigenvalue of Σ_f − Σ_N (bounded)."""
    terminal = problem.terminal if terminal is None else terminal
    gap = problem.target_cov - final_cov
    miss = -float(np.linalg.eigvalsh(0.5 * (gap + gap.T)).min()) if terminal == "bounded" else float(np.abs(gap).max())
    return max(miss, 0.0) / max(1.0, float(np.abs(problem.target_cov).max()))


def _dual_pass(problem: CovarianceSteeringProblem, terminal: Terminal = "exact"):
    """Either terminal by :func:`_dual_ascent`, shaped like a :func:`_solve_nlp` pass."""
    t0 = time.perf_counter()
    Lam, gains, iterations = _dual_ascent(problem, bounded=terminal == "bounded")
    seconds = time.perf_counter() - t0
    success = terminal_violation(problem, propagate_covariances(problem, gains)[-1], terminal) <= 1e-9
    status = "Dual_Newton_Converged" if success else "Dual_Newton_Stalled"
    return gains, {"return_status": status, "success": success, "iter_count": iterations}, Lam, seconds, 0.0, True


Method = Literal["ipopt", "dual"]


def solve_covariance(
    problem: CovarianceSteeringProblem, time_limit: float = 60.0, method: Method = "ipopt"
) -> CovarianceSolution:
    """The covariance part, by ``method``:

    ``ipopt``
        IPOPT on the Cholesky-factor NLP, its answer certified by the dual; an uncertified
        KKT point is replaced by Newton ascent on the dual, polished by IPOPT.
    ``dual``
        Newton ascent on the concave dual of the convex relaxation (:func:`_dual_ascent`),
        which is global by convexity and needs no symbolic build: about 10× faster than
        IPOPT at n = 8, N = 80 and 40× at n = 16, N = 128 (``bench/covariance_steering.py``).

    A bounded terminal is first tried as exact: if the multiplier Λ of Σ_N = Σ_f is PSD, that
    point satisfies the KKT conditions of Σ_N ⪯ Σ_f too (the problem is convex in (Σ, KΣ)), so
    it is the optimum — the common case, where the bound is active in every direction. Only
    otherwise is the slack form Σ_f − Σ_N = S Sᵀ solved, which is degenerate where the bound
    is active (S loses rank) and takes many more iterations.
    """
    exact_feasible = problem.last_step_slack() > 0
    passes = []

    def remaining() -> float:
        """The time limit bounds the solves together (builds apart)."""
        return time_limit - sum(p_[1] for p_ in passes)

    if method == "dual" and problem.terminal == "bounded":
        gains, stats, Lam, seconds, build, cached = _dual_pass(problem, "bounded")
        passes.append((stats, seconds, build, cached))
        accept = bool(stats.get("success"))
    elif problem.terminal == "exact" or exact_feasible:
        first = _dual_pass(problem) if method == "dual" else _solve_nlp(problem, "exact", remaining())
        gains, stats, Lam, seconds, build, cached = first
        passes.append((stats, seconds, build, cached))
        scale = max(1.0, float(np.abs(Lam).max()))
        accept = problem.terminal == "exact" or (
            stats.get("success") and np.linalg.eigvalsh(Lam).min() >= -1e-7 * scale
        )
    else:
        accept = False
    if not accept:
        gains, stats, Lam, seconds, build, cached = _solve_nlp(problem, "bounded", remaining())
        passes.append((stats, seconds, build, cached))
    covs = propagate_covariances(problem, gains)
    cost = _cost(problem, gains, covs)
    gap = duality_gap(problem, cost, Lam)
    if (gap is None or gap > CERTIFICATE_TOLERANCE) and problem.terminal == "exact" and method == "ipopt":
        # a KKT point of the nonconvex NLP that the dual does not certify: climb the concave
        # dual to its maximum and let IPOPT polish from the gains it gives
        t0 = time.perf_counter()
        start = _dual_ascent(problem)[1]
        dual_seconds = time.perf_counter() - t0
        gains2, stats2, Lam2, seconds2, build2, cached2 = _solve_nlp(problem, "exact", remaining(), start)
        passes.append((stats2, seconds2 + dual_seconds, build2, cached2))
        cost2 = _cost(problem, gains2)
        gap2 = duality_gap(problem, cost2, Lam2)
        if stats2.get("success") and cost2 < cost:
            gains, stats, cost, gap = gains2, stats2, cost2, gap2
            covs = propagate_covariances(problem, gains)
    # a point that misses the terminal constraint (IPOPT stopped early, say) is not certified
    # whatever its gap: its cost may lie below the optimum
    feasible = terminal_violation(problem, covs[-1]) <= TERMINAL_TOLERANCE
    certified = feasible and gap is not None and gap <= CERTIFICATE_TOLERANCE
    return CovarianceSolution(
        gains=gains,
        covariances=covs,
        cost=cost,
        status=str(stats.get("return_status", "unknown")),
        success=bool(stats.get("success", False)),
        iterations=sum(int(p_[0].get("iter_count", 0)) for p_ in passes),
        seconds=sum(p_[1] for p_ in passes),
        build_seconds=sum(p_[2] for p_ in passes if not p_[3]),
        cached=all(p_[3] for p_ in passes),
        passes=len(passes),
        duality_gap=gap,
        certified=certified,
        solver="ipopt" if method == "ipopt" or len(passes) > 1 else "dual_newton",
    )


def _cost(problem: CovarianceSteeringProblem, gains: np.ndarray, covs: np.ndarray | None = None) -> float:
    covs = propagate_covariances(problem, gains) if covs is None else covs
    cost = sum(np.trace(problem.R @ K @ S @ K.T) for K, S in zip(gains, covs[:-1], strict=True))
    if problem.state_weight is not None:
        cost += sum(np.trace(problem.state_weight @ S) for S in covs[:-1])
    return float(cost)


def _tril_from_np(vec: np.ndarray, n: int) -> np.ndarray:
    out = np.zeros((n, n))
    out[_tril_index(n)] = vec
    return out


def propagate_covariances(problem: CovarianceSteeringProblem, gains: np.ndarray) -> np.ndarray:
    """Σ_{k+1} = (A_k + B_k K_k) Σ_k (A_k + B_k K_k)ᵀ + D_k D_kᵀ, exactly in floating point."""
    covs = [problem.initial_cov]
    for s, K in zip(problem.systems, gains, strict=True):
        M = s.A + s.B @ K
        nxt = M @ covs[-1] @ M.T + s.D @ s.D.T
        covs.append(0.5 * (nxt + nxt.T))
    return np.stack(covs)


# ---- both parts --------------------------------------------------------------------------------


@dataclass(frozen=True)
class CovarianceSteeringResult:
    gains: np.ndarray  # (N, m, n)
    feedforward: np.ndarray  # (N, m)
    means: np.ndarray  # (N+1, n)
    covariances: np.ndarray  # (N+1, n, n)
    cost: float
    mean_cost: float
    covariance_cost: float
    status: str
    converged: bool
    covariance: CovarianceSolution
    mean: MeanSolution


def steer(
    problem: CovarianceSteeringProblem, time_limit: float = 60.0, method: Method = "ipopt"
) -> CovarianceSteeringResult:
    """Solve both parts; ``converged`` when both succeeded and the covariance is certified."""
    problem.validate()
    mean = solve_mean(problem)
    cov = solve_covariance(problem, time_limit, method)
    converged = cov.success and cov.certified and mean.status == "solved"
    if converged:
        status = "solved"
    elif cov.success and not cov.certified:
        status = "local_optimum: IPOPT converged but the duality gap does not certify a global optimum"
    else:
        status = f"covariance: {cov.status}; mean: {mean.status}"
    return CovarianceSteeringResult(
        gains=cov.gains,
        feedforward=mean.feedforward,
        means=mean.means,
        covariances=cov.covariances,
        cost=mean.cost + cov.cost,
        mean_cost=mean.cost,
        covariance_cost=cov.cost,
        status=status,
        converged=converged,
        covariance=cov,
        mean=mean,
    )
