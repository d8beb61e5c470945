"""The Lagrange dual of the convex relaxation: its value (a certificate for any feasible
policy) and Newton ascent on it (the ``dual`` method)."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ocp.control.covariance_steering.passes import Pass
from ocp.control.covariance_steering.problem import (
    CovarianceSteeringProblem,
    Terminal,
    propagate_covariances,
    terminal_violation,
)
from ocp.control.covariance_steering.transcription import _tril_index


@dataclass(frozen=True)
class DualPoint:
    """The Lagrange dual at one terminal multiplier Λ: its value g(Λ), the Riccati gains and closed
    loops, and the G_k⁻¹ its gradient needs."""

    value: float  # g(Λ)
    gains: list[np.ndarray]  # K_k = −G_k⁻¹ B_kᵀ P_{k+1} A_k
    loops: list[np.ndarray]  # A_k + B_k K_k
    G_inv: list[np.ndarray]  # (R + B_kᵀ P_{k+1} B_k)⁻¹


def dual_backward(problem: CovarianceSteeringProblem, Lam: np.ndarray) -> DualPoint | None:
    """Backward Riccati from P_N = Λ; ``None`` outside the dual's domain (some G_k ⊁ 0).

    The Lagrange dual of the convex relaxation (dualising the covariance dynamics) is
    ``g(Λ) = tr(P_0 Σ_0) + Σ_k tr(P_{k+1} D_k D_kᵀ) − tr(Λ Σ_f)``, finite exactly when every
    ``G_k = R + B_kᵀ P_{k+1} B_k ≻ 0``; it is concave, a lower bound on every feasible cost,
    and its gradient is ``Σ_N(Λ) − Σ_f`` under the gains K_k."""
    N, Q = problem.steps, problem.state_weight
    P, value = Lam, -float(np.sum(Lam * problem.target_cov))
    gains: list[np.ndarray] = [np.empty(0)] * N
    loops: list[np.ndarray] = [np.empty(0)] * N
    G_inv: list[np.ndarray] = [np.empty(0)] * N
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
    return DualPoint(value + float(np.sum(P * problem.initial_cov)), gains, loops, G_inv)


def duality_gap(problem: CovarianceSteeringProblem, cost: float, Lam: np.ndarray) -> float | None:
    """``cost − g(Λ)`` relative to the cost: a certificate of global optimality when ≈ 0 and
    Λ is dual feasible (in the domain, and PSD for a bounded terminal); ``None`` otherwise."""
    point = dual_backward(problem, Lam)
    if point is None or (
        problem.terminal == "bounded" and np.linalg.eigvalsh(Lam).min() < -1e-9 * max(1.0, np.abs(Lam).max())
    ):
        return None
    return (cost - point.value) / max(abs(cost), 1e-300)


def dual_ascent(
    problem: CovarianceSteeringProblem,
    tolerance: float = 1e-11,
    max_iterations: int = 60,
    bounded: bool = False,
    start: np.ndarray | None = None,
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
    (Λ ≻ 0 keeps every G_k ≻ 0, and Σ_N = Σ_f − μΛ⁻¹ ⪯ Σ_f: every iterate is feasible). A stage
    ends when its Newton decrement falls below 1e-13 of g, or no step ascends any more (the
    gradient alone stalled at the rounding of Σ_N(Λ), ~1e-9, and ran into the iteration cap:
    480 iterations, 20 s at n = 16, N = 128)."""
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
    first = dual_backward(problem, Lam)
    assert first is not None  # Λ = 0 (or I, bounded) is in the domain: every G_k = R (+ BᵀB) ≻ 0
    state: DualPoint = first
    mu = 1e-2 * max(1.0, abs(state.value)) / n if bounded else 0.0
    if bounded and start is not None:  # the exact terminal's multiplier, made positive definite
        w, V = np.linalg.eigh(0.5 * (start + start.T))
        near = (V * np.clip(w, 1e-3 * max(w.max(), 1e-12), None)) @ V.T
        there = dual_backward(problem, near)
        if there is not None:
            Lam, state, mu = near, there, 1e-4 * max(1.0, abs(there.value)) / n
    mu_final = 1e-12 * max(1.0, abs(state.value))
    #: a barrier stage ends when its Newton decrement is below this (the merit's rounding is ~1e-16 of it)
    stage_tolerance = 1e-13 * max(1.0, abs(state.value))
    mu_cap = 1e-8 * max(1.0, abs(state.value)) / n

    def infeasible(final_cov) -> bool:
        gap = Sf - final_cov
        return float(np.linalg.eigvalsh(0.5 * (gap + gap.T)).min()) < -1e-10 * scale

    def merit(st, L):
        return st.value + (mu * float(np.linalg.slogdet(L)[1]) if bounded else 0.0)

    iterations = 0
    for iterations in range(1, max_iterations * (8 if bounded else 1) + 1):  # noqa: B007 (reported after the loop)
        loops, G_inv = state.loops, state.G_inv
        covs = forward(loops)
        grad = covs[-1] - Sf
        Lam_inv = np.linalg.inv(Lam) if bounded else np.zeros((n, n))
        if bounded:
            grad = grad + mu * Lam_inv
        if np.abs(grad).max() <= tolerance * scale:
            if not bounded or mu <= mu_final:
                break
            mu = max(mu / 30, mu_final)
            continue
        g = grad[rows, cols] * weights
        dP = basis.copy()
        dK: list[np.ndarray] = [np.empty(0)] * N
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
        if bounded and float(g @ step) <= stage_tolerance:
            # the Newton decrement gᵀ(−H⁻¹g) bounds twice what this stage can still gain: done
            # (the gradient can stall far above ``tolerance`` at small μ: rounding of Σ_N(Λ))
            if mu <= mu_final:
                if infeasible(covs[-1]) and mu_final < mu_cap:
                    # the slack μΛ⁻¹ of an active direction fell below that rounding, which then
                    # leaves Σ_N above Σ_f: end at a larger μ (its gap n·μ stays ≤ 1e-8 of g)
                    mu_final = mu = 10 * mu_final
                    continue
                break
            mu = max(mu / 30, mu_final)
            continue
        a = 1.0
        while a > 1e-12:
            d = np.zeros((n, n))
            d[rows, cols] = a * step
            d = d + d.T - np.diag(np.diag(d))
            if bounded and np.linalg.eigvalsh(Lam + d).min() <= 0:
                a *= 0.5
                continue
            candidate = dual_backward(problem, Lam + d)
            if candidate is not None and merit(candidate, Lam + d) >= (
                current + 1e-4 * a * float(g @ step) - 1e-13 * abs(current)
            ):
                break
            a *= 0.5
        else:  # no ascent left at this precision
            if bounded and mu > mu_final:
                mu = max(mu / 30, mu_final)
                continue
            break
        assert candidate is not None  # the line search broke on one
        Lam, state = Lam + d, candidate
    return Lam, np.stack(state.gains), iterations


def dual_pass(
    problem: CovarianceSteeringProblem, terminal: Terminal = "exact", start: np.ndarray | None = None
) -> Pass:
    """Either terminal by :func:`dual_ascent`: no build, nothing to cache. ``start``: for a
    bounded terminal, the multiplier of an exact pass to begin near."""
    t0 = time.perf_counter()
    bounded = terminal == "bounded"

    def met(gains) -> bool:
        return terminal_violation(problem, propagate_covariances(problem, gains)[-1], terminal) <= 1e-9

    done = 0
    if bounded and start is not None:  # near the answer when the bound is active almost everywhere;
        # from far off the centre of the barrier's first μ it can take long: then from Λ = I
        Lam, gains, done = dual_ascent(problem, max_iterations=10, bounded=True, start=start)
        if met(gains) and done < 80:  # 80: the cap of 10 iterations a stage, reached
            return _pass(Lam, gains, done, time.perf_counter() - t0, True)
    Lam, gains, iterations = dual_ascent(problem, bounded=bounded)
    return _pass(Lam, gains, done + iterations, time.perf_counter() - t0, met(gains))


def _pass(Lam, gains, iterations: int, seconds: float, success: bool) -> Pass:
    status = "Dual_Newton_Converged" if success else "Dual_Newton_Stalled"
    return Pass(gains=gains, multiplier=Lam, status=status, success=success, iterations=iterations, seconds=seconds)
