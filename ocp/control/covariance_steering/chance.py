"""Covariance steering with chance constraints: Pr(aᵀx_k ≤ b) ≥ 1 − ε on the state, or on the
input u_k = K_k(x_k − μ_k) + v_k, held through their Gaussian equivalents

    aᵀμ_k + q √(aᵀΣ_k a) ≤ b   (state),      aᵀv_k + q √(aᵀK_kΣ_kK_kᵀa) ≤ b   (input),

with q = Φ⁻¹(1 − ε) (Okamoto, Goldshtein & Tsiotras 2018). They couple the mean and the
covariance, so the two parts no longer separate: one NLP in (v_k, μ_k, W_k = K_kL_k, L_k) with
Σ_k = L_kL_kᵀ — √(aᵀΣ_k a) = ‖L_kᵀa‖, √(aᵀK_kΣ_kK_kᵀa) = ‖W_kᵀa‖ — built in CasADi once per
structure (the data, a, b and q as parameters) and solved by IPOPT from the unconstrained
optimum, the factors' diagonals bounded below by 0 (L and L·diag(±1) are the same Σ; without the
bound IPOPT's path passed between mirror images and its local optimum turned on the 13th digit
of the data). Each constraint q‖y‖ ≤ b − aᵀm enters as b − aᵀm ≥ ε and q²‖y‖² ≤ (b − aᵀm − ε)²,
smooth where y vanishes (an input that needs no feedback in that direction), where the norm
is not; ε = 3·10⁻⁵ max(1, |b|) keeps the margin met where y → 0, at that cost in b.

The problem is nonconvex (the constraints are concave in Σ): IPOPT's answer is a local
optimum. Its certificate is the unconstrained problem's certified optimum, a lower bound:
the relative gap between the two bounds how far the answer can be from the global optimum,
and certifies it where the constraints are inactive.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import lru_cache
from statistics import NormalDist
from typing import Any, Literal

import casadi as ca
import numpy as np

from ocp.control.covariance_steering.transcription import (
    IPOPT_TOLERANCE,
    _tril_count,
    _tril_entries,
    _tril_from_np,
    _tril_np,
    _tril_to_matrix,
    nlp_data,
)
from ocp.core.ipopt_watch import SILENT, IterationWatch
from ocp.errors import DomainError

#: a margin this far below zero (relative to max(1, |b|)) is a violated constraint
MARGIN_TOLERANCE = 1e-7
#: each constraint is held with this margin, relative to max(1, |b|) (see build)
BACKOFF = 3e-5


@dataclass(frozen=True)
class ChanceConstraint:
    """Pr(aᵀx_k ≤ b) ≥ 1 − ``risk`` (``on="input"``: of u_k) at each of ``steps``."""

    on: Literal["state", "input"]
    a: np.ndarray
    b: float
    risk: float
    steps: tuple[int, ...]

    @property
    def quantile(self) -> float:
        """Φ⁻¹(1 − ε): how many standard deviations of aᵀx the bound keeps away from the mean."""
        return NormalDist().inv_cdf(1.0 - self.risk)

    def margin(self, mean: np.ndarray, cov: np.ndarray) -> float:
        """b − aᵀm − q√(aᵀSa) for a mean m and covariance S of x_k (or u_k): ≥ 0 when it holds."""
        return self.b - float(self.a @ mean) - self.quantile * float(np.sqrt(max(self.a @ cov @ self.a, 0.0)))


def margins(
    constraints: tuple[ChanceConstraint, ...],
    means: np.ndarray,
    covs: np.ndarray,
    feedforward: np.ndarray,
    gains: np.ndarray,
) -> list[np.ndarray]:
    """Per constraint, b − aᵀm_k − q√(aᵀS_k a) at each of its steps: m, S the mean and covariance
    of x_k (state) or of u_k = K_k(x_k − μ_k) + v_k (input). Negative: violated."""
    out = []
    for c in constraints:
        values = []
        for k in c.steps:
            if c.on == "state":
                mean, cov = means[k], covs[k]
            else:
                mean, cov = feedforward[k], gains[k] @ covs[k] @ gains[k].T
            values.append(c.margin(mean, cov))
        out.append(np.asarray(values))
    return out


def check_fixed_steps(problem) -> None:
    """A state constraint at a step whose density the request fixes (step 0; step N with an
    exact terminal) that this density violates cannot be met by any policy: a 422 saying which
    and by how much."""
    N = problem.steps
    for i, c in enumerate(problem.chance_constraints):
        if c.on != "state":
            continue
        for k in c.steps:
            if k == 0:
                mean, cov, what = problem.initial_mean, problem.initial_cov, "the initial density"
            elif k == N and problem.terminal == "exact":
                mean, cov, what = problem.target_mean, problem.target_cov, "the target density"
            else:
                continue
            margin = c.margin(mean, cov)
            if margin < -MARGIN_TOLERANCE * max(1.0, abs(c.b)):
                raise DomainError(
                    f"chance_constraints[{i}] cannot hold at step {k}: {what} violates it by "
                    f"{-margin:.6g} (aᵀμ + Φ⁻¹(1 − ε)√(aᵀΣa) = {c.b - margin:.6g} > b = {c.b:.6g})",
                    loc=("chance_constraints", i),
                )


def _layout(problem) -> tuple[tuple[str, tuple[int, ...]], ...]:
    """The constraints as the NLP sees them: which expression, at which steps (fixed steps left out)."""
    N = problem.steps
    fixed = {0} | ({N} if problem.terminal == "exact" else set())
    return tuple(
        (c.on, tuple(k for k in c.steps if c.on == "input" or k not in fixed)) for c in problem.chance_constraints
    )


@dataclass(frozen=True)
class _Built:
    solver: ca.Function
    watch: IterationWatch
    build_seconds: float
    lbg: list[float]
    ubg: list[float]


@lru_cache(maxsize=16)
def build(
    n: int, m: int, p: int, N: int, terminal: str, state_cost: bool, layout: tuple[tuple[str, tuple[int, ...]], ...]
) -> _Built:
    """The joint NLP for one structure. Decision vector per step k: v_k, W_k, then (k < N−1)
    μ_{k+1} and the lower triangle of L_{k+1}; a bounded terminal's slack factor S last."""
    t0 = time.perf_counter()
    t = _tril_count(n)
    params: list = []
    z: list = []
    g: list = []
    lbg: list[float] = []
    ubg: list[float] = []
    cost: ca.SX = ca.SX(0)
    L0 = _tril_to_matrix(ca.SX.sym("l0", t), n)
    mu0, muf = ca.SX.sym("mu0", n), ca.SX.sym("muf", n)
    target = ca.SX.sym("target", t)
    rc, qc = ca.SX.sym("rc", m, m), ca.SX.sym("qc", n, n)
    Sf = _tril_to_matrix(target, n)
    Sf = Sf + Sf.T - ca.diag(ca.diag(Sf))

    def equal(expr) -> None:
        g.append(expr)
        lbg.extend([0.0] * expr.numel())
        ubg.extend([0.0] * expr.numel())

    Ls, mus, Ws, vs, reached_N = [L0], [mu0], [], [], None
    L, mu = L0, mu0
    for k in range(N):
        A, B, D = ca.SX.sym(f"A{k}", n, n), ca.SX.sym(f"B{k}", n, m), ca.SX.sym(f"D{k}", n, p)
        params += [ca.vec(A), ca.vec(B), ca.vec(D)]
        v = ca.SX.sym(f"v{k}", m)
        w = ca.SX.sym(f"w{k}", m * n)
        W = ca.reshape(w, m, n)
        z += [v, w]
        vs.append(v)
        Ws.append(W)
        cost += ca.sumsqr(rc @ v) + ca.sumsqr(rc @ W)
        if state_cost:
            cost += ca.sumsqr(qc @ L) + (ca.sumsqr(qc @ mu) if k > 0 else 0)
        Phi = A @ L + B @ W
        reached = Phi @ Phi.T + D @ D.T
        mean_next = A @ mu + B @ v
        if k < N - 1:
            mu = ca.SX.sym(f"mu{k + 1}", n)
            l_next = ca.SX.sym(f"l{k + 1}", t)
            z += [mu, l_next]
            L = _tril_to_matrix(l_next, n)
            equal(mu - mean_next)
            equal(_tril_entries(reached - L @ L.T, n))
            Ls.append(L)
            mus.append(mu)
        else:
            equal(muf - mean_next)
            if terminal == "exact":
                equal(_tril_entries(reached - Sf, n))
            else:
                s_ = ca.SX.sym("s", t)
                z.append(s_)
                S_ = _tril_to_matrix(s_, n)
                equal(_tril_entries(reached + S_ @ S_.T - Sf, n))
                reached_N = reached
    for i, (on, steps) in enumerate(layout):
        d = n if on == "state" else m
        a, b, q = ca.SX.sym(f"a{i}", d), ca.SX.sym(f"b{i}"), ca.SX.sym(f"q{i}")
        params += [a, b, q]
        for k in steps:
            if on == "input":
                mean, spread2 = a.T @ vs[k], ca.sumsqr(Ws[k].T @ a)
            elif k < N:
                mean, spread2 = a.T @ mus[k], ca.sumsqr(Ls[k].T @ a)
            else:  # a bounded terminal: Σ_N as the last step reaches it
                assert reached_N is not None
                mean, spread2 = a.T @ muf, a.T @ reached_N @ a
            # q√s ≤ b − aᵀm as  b − aᵀm ≥ ε  and  q²s ≤ (b − aᵀm − ε)²: smooth where s vanishes
            # (√ is not, and stalls IPOPT there); ε keeps the met margin ≥ 0 where s → 0 and
            # IPOPT's tolerance on q²s, 10⁻¹⁰, would be 10⁻⁵ on q√s
            room = b - mean - BACKOFF * ca.fmax(1.0, ca.fabs(b))
            g.append(ca.vertcat(-room, q**2 * spread2 - room**2))
            lbg.extend([-ca.inf, -ca.inf])
            ubg.extend([0.0, 0.0])
    params += [_tril_entries(L0, n), mu0, muf, target, ca.vec(rc), ca.vec(qc)]
    x, gg, pp = ca.vertcat(*z), ca.vertcat(*g), ca.vertcat(*params)
    watch = IterationWatch("chance_steering_watch", x.numel(), gg.numel(), pp.numel())
    opts: dict[str, Any] = {
        **SILENT,
        "iteration_callback": watch,
        "ipopt.tol": IPOPT_TOLERANCE,
        "ipopt.constr_viol_tol": 1e-10,
        "ipopt.max_iter": 1000,
    }
    solver = ca.nlpsol("chance_steering", "ipopt", {"x": x, "p": pp, "f": cost, "g": gg}, opts)
    return _Built(solver, watch, time.perf_counter() - t0, lbg, ubg)


@dataclass(frozen=True)
class ChanceSolution:
    """The joint NLP's answer with chance constraints: the gains (N, m, n) and feed-forward (N, m),
    and how IPOPT ended."""

    gains: np.ndarray
    feedforward: np.ndarray
    status: str
    success: bool
    iterations: int
    seconds: float
    build_seconds: float
    cached: bool


def solve_chance(problem, time_limit: float, start_gains: np.ndarray, start_feedforward: np.ndarray) -> ChanceSolution:
    """IPOPT on the joint NLP from (``start_gains``, ``start_feedforward``), the unconstrained optimum."""
    N, n, m, p = problem.steps, problem.n, problem.m, problem.p
    t = _tril_count(n)
    layout = _layout(problem)
    misses = build.cache_info().misses
    built = build(n, m, p, N, problem.terminal, problem.state_weight is not None, layout)
    cached = build.cache_info().misses == misses
    data, L0, rc, qc = nlp_data(problem)
    data += [np.concatenate([np.asarray(c.a, float), [c.b, c.quantile]]) for c in problem.chance_constraints]
    data += [_tril_np(L0), problem.initial_mean, problem.target_mean, _tril_np(problem.target_cov), rc, qc]
    params = np.concatenate(data)
    # the start: the unconstrained optimum, its Cholesky factors and means propagated exactly
    parts, S, mu = [], problem.initial_cov, problem.initial_mean
    for k, (s, K) in enumerate(zip(problem.systems, start_gains, strict=True)):
        v = start_feedforward[k]
        parts += [v, (K @ np.linalg.cholesky(S)).reshape(-1, order="F")]
        M = s.A + s.B @ K
        S = M @ S @ M.T + s.D @ s.D.T
        S = 0.5 * (S + S.T)
        mu = s.A @ mu + s.B @ v
        if k < N - 1:
            parts += [mu, _tril_np(np.linalg.cholesky(S))]
    if problem.terminal == "bounded":
        w, V = np.linalg.eigh(problem.target_cov - S)
        floor = 1e-3 * max(w.max(), np.trace(problem.target_cov) / n)
        parts.append(_tril_np(np.linalg.cholesky((V * np.clip(w, floor, None)) @ V.T)))
    x0 = np.concatenate(parts)
    lbx = _factor_bounds(n, m, N, problem.terminal == "bounded")
    t0 = time.perf_counter()
    sol, stats = built.watch.solve(
        built.solver,
        time_limit,
        x0=np.maximum(x0, lbx),
        p=params,
        lbx=lbx,
        lbg=built.lbg,
        ubg=built.ubg,
    )
    seconds = time.perf_counter() - t0
    zz = np.asarray(sol["x"]).ravel()
    Ls, Ws, vs, at = [L0], [], [], 0
    for k in range(N):
        vs.append(zz[at : at + m])
        at += m
        Ws.append(zz[at : at + m * n].reshape(m, n, order="F"))
        at += m * n
        if k < N - 1:
            at += n
            Ls.append(_tril_from_np(zz[at : at + t], n))
            at += t
    gains = np.stack([np.linalg.solve(Ls[k].T, Ws[k].T).T for k in range(N)])
    return ChanceSolution(
        gains=gains,
        feedforward=np.stack(vs),
        status=str(stats.get("return_status", "unknown")),
        success=bool(stats.get("success", False)),
        iterations=int(stats.get("iter_count", 0)),
        seconds=seconds,
        build_seconds=built.build_seconds,
        cached=cached,
    )


def _factor_bounds(n: int, m: int, N: int, bounded: bool) -> np.ndarray:
    """Lower bounds of the decision vector: 0 on the diagonals of the Cholesky factors L_k (and a
    bounded terminal's S), −∞ elsewhere. L and L·diag(±1) are the same Σ: without the bound each
    covariance has 2ⁿ mirror images and IPOPT's path between them turns on the last digits."""
    t = _tril_count(n)
    cols, rows = np.triu_indices(n)  # the lower triangle's entries in _tril_entries' order
    diagonal = np.where(rows == cols, 0.0, -np.inf)
    parts = []
    for k in range(N):
        parts.append(np.full(m + m * n, -np.inf))  # v_k, W_k
        if k < N - 1:
            parts += [np.full(n, -np.inf), diagonal]
    if bounded:
        parts.append(diagonal)
    out = np.concatenate(parts)
    assert out.size == N * (m + m * n) + (N - 1) * (n + t) + (t if bounded else 0)
    return out
