"""Steering Gaussians: the Bures formula in reduced coordinates, and with noise the Schrödinger
bridge's closed form."""

from __future__ import annotations

import numpy as np

from ocp.control.density_steering.policies import AffinePolicy, SteeringResult
from ocp.control.density_steering.reach import Reach
from ocp.core.linalg import psd_power, rank_tolerance, symmetric
from ocp.errors import DomainError
from ocp.transport.gaussian import Gaussian, brenier_matrix, bures_squared


def steer_gaussian(reach: Reach, initial: Gaussian, target: Gaussian) -> SteeringResult:
    """The least-energy steering N(μ0, Σ0) → N(μN, ΣN): the coupling
    ``x_N − μ_N = G^{1/2} Γ G^{−1/2} Φ (x_0 − μ_0)`` with Γ the Brenier matrix between the reduced
    covariances, its cost the Bures formula between the reduced Gaussians, and the affine state
    feedback that realises its paths (the conditional mean of the open-loop input given x_k)."""
    root, inv_root = psd_power(reach.G, 0.5), psd_power(reach.G, -0.5)
    src = initial.pushforward(inv_root @ reach.Phi, np.zeros(initial.dim))
    dst = target.pushforward(inv_root, np.zeros(target.dim))
    cost = bures_squared(src, dst)
    M = root @ brenier_matrix(src.cov, dst.cov) @ inv_root @ reach.Phi
    shift = target.mean - reach.Phi @ initial.mean
    S = reach.P + reach.Q @ (M - reach.Phi)  # x_k − μ_k = S_k (x_0 − μ_0)
    means = reach.P @ initial.mean + reach.Q @ shift
    covs = np.stack([symmetric(s @ initial.cov @ s.T) for s in S])
    L = reach.H @ (M - reach.Phi)
    gains = np.stack(
        [L[k] @ initial.cov @ S[k].T @ np.linalg.pinv(covs[k], hermitian=True) for k in range(reach.steps)]
    )
    policy = AffinePolicy(gains, reach.H @ shift, means, covs)
    return SteeringResult(cost, "bures", reach.times, policy)


def _entropic_cross_covariance(a: np.ndarray, b: np.ndarray, noise: float) -> np.ndarray:
    r"""Cov(y₀, y₁) of the entropic optimal coupling of N(0, a) and N(0, b) for
    :math:`\min E|y_1 - y_0|^2 + 2ε\,KL(π \,|\, N(0,a) ⊗ N(0,b))`:
    :math:`C = 2 a^{1/2} (D + εI)^{-1} a^{1/2} b` with :math:`D = (4 a^{1/2} b a^{1/2} + ε^2 I)^{1/2}`
    (Janati, Muzellec, Peyré & Cuturi, NeurIPS 2020, written so that a singular ``a`` — a point —
    is allowed); it solves :math:`εC = a(b - C^\top a^{+} C)`."""
    ah = psd_power(a, 0.5)
    D = psd_power(4.0 * ah @ b @ ah + noise**2 * np.eye(len(a)), 0.5)
    return 2.0 * ah @ np.linalg.solve(D + noise * np.eye(len(a)), ah @ b)


def steer_gaussian_bridge(reach: Reach, initial: Gaussian, target: Gaussian, noise: float) -> SteeringResult:
    r"""The Schrödinger bridge N(μ0, Σ0) → N(μ1, Σ1) of ``dx = (Ax + Bu) dt + √ε B R^{-1/2} dw``
    (continuous time): the least E∫uᵀRu dt that carries the one onto the other.

    In reduced coordinates the end-point coupling is the entropic optimal coupling of the reduced
    Gaussians with the prior's kernel exp(−|y₁ − y₀|²/(2ε)) (Chen, Georgiou & Pavon, "Optimal
    steering of a linear stochastic system to a final probability distribution", Parts I–II,
    IEEE TAC 2016), and by Girsanov the energy is 2ε KL(path law | prior's):
    :math:`E|Δy|^2 - ε d - ε \log\det(S/ε)` with S the reduced Cov(y₁ | y₀). Between the ends the
    state is the prior's bridge, so its law at t is Gaussian and the optimal feedback is the
    least-energy input to the expected end, ``u = to_go (E[x₁ | x_t = x] − to_end x)``, affine."""
    if not reach.continuous:
        raise DomainError("noise (the Schrödinger bridge) is served in continuous time", ("noise",))
    if np.linalg.eigvalsh(target.cov).min() <= rank_tolerance(np.linalg.eigvalsh(target.cov)):
        raise DomainError(
            "with noise the target covariance must be positive definite: a bridge onto a degenerate "
            "Gaussian costs infinite energy",
            ("target", "cov"),
        )
    root, inv_root = psd_power(reach.G, 0.5), psd_power(reach.G, -0.5)
    M0 = inv_root @ reach.Phi
    a, b = symmetric(M0 @ initial.cov @ M0.T), symmetric(inv_root @ target.cov @ inv_root)
    C = _entropic_cross_covariance(a, b, noise)
    S = symmetric(b - C.T @ np.linalg.pinv(a, hermitian=True) @ C)
    d = len(a)
    gap = inv_root @ target.mean - M0 @ initial.mean
    sign, logdet = np.linalg.slogdet(S / noise)
    if sign <= 0:
        raise DomainError("the bridge's conditional covariance is singular: give a larger noise", ("noise",))
    cost = float(gap @ gap + np.trace(a) + np.trace(b) - 2.0 * np.trace(C) - noise * d - noise * logdet)
    # back to the states: Cov(x₀, x₁) = M0⁻¹ C G^{1/2}
    cross = np.linalg.solve(M0, C) @ root
    means, covs, gains, feedforward = [], [], [], []
    for k in range(reach.steps + 1):
        F = reach.P[k] - reach.Q[k] @ reach.Phi  # x_k = F x₀ + Q_k x₁ + bridge noise
        means.append(F @ initial.mean + reach.Q[k] @ target.mean)
        covs.append(
            symmetric(
                F @ initial.cov @ F.T
                + F @ cross @ reach.Q[k].T
                + reach.Q[k] @ cross.T @ F.T
                + reach.Q[k] @ target.cov @ reach.Q[k].T
                + noise * reach.bridge[k]
            )
            if k < reach.steps
            else symmetric(target.cov)
        )
        if k < reach.steps:
            with_end = cross.T @ F.T + target.cov @ reach.Q[k].T  # Cov(x₁, x_k)
            gains.append(reach.to_go[k] @ (with_end @ np.linalg.pinv(covs[k], hermitian=True) - reach.to_end[k]))
            feedforward.append(reach.to_go[k] @ (target.mean - reach.to_end[k] @ means[k]))
    policy = AffinePolicy(np.stack(gains), np.stack(feedforward), np.stack(means), np.stack(covs))
    return SteeringResult(cost, "bures", reach.times, policy)
