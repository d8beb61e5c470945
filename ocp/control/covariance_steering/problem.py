"""The covariance-steering problem, with no reference to any solver, and what every method
needs of it: the covariances a policy propagates, its cost, how far it misses the terminal."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Literal

import numpy as np

from ocp.errors import DomainError

Terminal = Literal["exact", "bounded"]

#: A relative duality gap at most this certifies a solution as the global optimum.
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
    #: Pr(aᵀx_k ≤ b) ≥ 1 − ε on states or inputs (:class:`~.chance.ChanceConstraint`)
    chance_constraints: tuple = ()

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


def propagate_covariances(problem: CovarianceSteeringProblem, gains: np.ndarray) -> np.ndarray:
    """Σ_{k+1} = (A_k + B_k K_k) Σ_k (A_k + B_k K_k)ᵀ + D_k D_kᵀ, exactly in floating point."""
    covs = [problem.initial_cov]
    for s, K in zip(problem.systems, gains, strict=True):
        M = s.A + s.B @ K
        nxt = M @ covs[-1] @ M.T + s.D @ s.D.T
        covs.append(0.5 * (nxt + nxt.T))
    return np.stack(covs)


def covariance_cost(problem: CovarianceSteeringProblem, gains: np.ndarray, covs: np.ndarray | None = None) -> float:
    r"""The covariance part of the cost, :math:`\sum_k \operatorname{tr}(R K_k \Sigma_k K_k^\top)`
    (plus :math:`\operatorname{tr}(Q \Sigma_k)` with a state weight).

    Parameters
    ----------
    problem : CovarianceSteeringProblem
    gains : ndarray, shape (N, m, n)
        :math:`K_k` of :math:`u_k = K_k (x_k - \mu_k) + v_k`.
    covs : ndarray, shape (N+1, n, n), optional
        :math:`\Sigma_k` under ``gains``; propagated from Σ_0 when not given.

    Returns
    -------
    float
    """
    covs = propagate_covariances(problem, gains) if covs is None else covs
    cost = sum(np.trace(problem.R @ K @ S @ K.T) for K, S in zip(gains, covs[:-1], strict=True))
    if problem.state_weight is not None:
        cost += sum(np.trace(problem.state_weight @ S) for S in covs[:-1])
    return float(cost)


def terminal_violation(
    problem: CovarianceSteeringProblem, final_cov: np.ndarray, terminal: Terminal | None = None
) -> float:
    """How far Σ_N misses the terminal constraint, relative to max(1, max|Σ_f|): the largest
    entry of |Σ_N − Σ_f| (exact), the most negative eigenvalue of Σ_f − Σ_N (bounded)."""
    terminal = problem.terminal if terminal is None else terminal
    gap = problem.target_cov - final_cov
    miss = -float(np.linalg.eigvalsh(0.5 * (gap + gap.T)).min()) if terminal == "bounded" else float(np.abs(gap).max())
    return max(miss, 0.0) / max(1.0, float(np.abs(problem.target_cov).max()))
