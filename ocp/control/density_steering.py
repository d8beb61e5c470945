r"""Steering any density onto another through a linear system: optimal transport over it.

The least-energy transfer :math:`x_0 \to x_N` of :math:`x_{k+1} = A_k x_k + B_k u_k` (cost
:math:`\sum_k u_k^\top R u_k`) costs

.. math:: c(x_0, x_N) = (x_N - \Phi x_0)^\top G^{-1} (x_N - \Phi x_0),

with :math:`\Phi = A_{N-1}\cdots A_0` and the reachability Gramian
:math:`G = \sum_k \Phi(N,k{+}1) B_k R^{-1} B_k^\top \Phi(N,k{+}1)^\top`; its inputs are
:math:`u_k = R^{-1} B_k^\top \Phi(N,k{+}1)^\top G^{-1}(x_N - \Phi x_0)`. In continuous time
(:math:`\dot x = Ax + Bu` on :math:`[0, T]`) :math:`\Phi = e^{AT}` and
:math:`G = \int_0^T e^{A(T-\tau)} B R^{-1} B^\top e^{A^\top (T-\tau)} d\tau`, the cost
:math:`\int u^\top R u\,dt`. Steering a density at least expected energy is optimal transport
with the cost :math:`c`; after :math:`y_0 = G^{-1/2}\Phi x_0`, :math:`y_N = G^{-1/2} x_N` it is
ordinary quadratic transport (Chen, Georgiou & Pavon, "Optimal transport over a linear dynamical
system", IEEE TAC 62(5), 2017), solved here by the Bures formula (Gaussians) or the exact LP
(weighted samples, POT's network simplex).

Every path is affine in its two ends: :math:`x_k = P_k x_0 + Q_k (x_N - \Phi x_0)` and
:math:`u_k = H_k (x_N - \Phi x_0)` (:class:`Reach`), at the steps (discrete) or at the
:math:`N + 1` equally spaced times (continuous).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from ocp.control.feedback import LinearSystem
from ocp.core.linalg import psd_power, rank_tolerance, symmetric
from ocp.errors import DomainError
from ocp.transport.discrete import Empirical, exact_plan
from ocp.transport.gaussian import Gaussian, brenier_matrix, bures_squared

__all__ = [
    "AffinePolicy",
    "Reach",
    "SamplePolicy",
    "SteeringResult",
    "continuous_reach",
    "discrete_reach",
    "steer_gaussian",
    "steer_samples",
]

#: G's eigenvalues below this times its largest are unreachable directions
REACH_TOLERANCE = 1e-10


@dataclass(frozen=True)
class Reach:
    """What the least-energy transfers of one system over one horizon share.

    ``Phi`` (d, d) the free transition to the end, ``G`` (d, d) the reachability Gramian;
    per reported step k (``times`` (N+1,)): ``P[k]``, ``Q[k]`` (d, d) with
    ``x_k = P[k] x_0 + Q[k] (x_N − Φ x_0)``, and ``H[k]`` (m, d) with ``u_k = H[k] (x_N − Φ x_0)``
    (k < N; in continuous time the input at ``times[k]``)."""

    Phi: np.ndarray
    G: np.ndarray
    P: np.ndarray
    Q: np.ndarray
    H: np.ndarray
    times: np.ndarray
    R: np.ndarray
    continuous: bool

    @property
    def steps(self) -> int:
        return int(self.H.shape[0])

    def cost(self, x0: np.ndarray, xN: np.ndarray) -> np.ndarray:
        """c(x_0, x_N) row by row: ``x0``, ``xN`` (n, d)."""
        gap = xN - x0 @ self.Phi.T
        return np.einsum("ij,ij->i", gap @ np.linalg.inv(self.G), gap)

    def reduce(self, points: np.ndarray, initial: bool) -> np.ndarray:
        """``G^{-1/2} Φ x`` (initial) or ``G^{-1/2} x`` (target), row by row."""
        root = psd_power(self.G, -0.5)
        return points @ (root @ self.Phi).T if initial else points @ root

    def paths(self, x0: np.ndarray, xN: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The states (N+1, n, d) and inputs (N, n, m) of the transfers ``x0[i] → xN[i]``."""
        gap = xN - x0 @ self.Phi.T
        states = np.einsum("kab,nb->kna", self.P, x0) + np.einsum("kab,nb->kna", self.Q, gap)
        return states, np.einsum("kab,nb->kna", self.H, gap)


def _check_reachable(G: np.ndarray, steps: str) -> None:
    w, v = np.linalg.eigh(symmetric(G))
    bad = w <= max(REACH_TOLERANCE * float(w.max(initial=0.0)), rank_tolerance(w))
    if bad.any():
        directions = np.round(v[:, bad].T, 6).tolist()
        raise DomainError(
            f"the system cannot reach every state {steps}: its reachability Gramian is singular, "
            f"the directions {directions} cannot be steered (add inputs or steps, or change A)",
            ("system",),
        )


def discrete_reach(systems: list[LinearSystem], R: np.ndarray) -> Reach:
    """The :class:`Reach` of ``x_{k+1} = A_k x_k + B_k u_k``, k = 0..N−1."""
    N, d = len(systems), systems[0].A.shape[0]
    Rinv = np.linalg.inv(R)
    # Φ(N, k+1) for k = N−1 .. 0, built backwards
    after = [np.eye(d)] * N
    for k in range(N - 2, -1, -1):
        after[k] = after[k + 1] @ systems[k + 1].A
    Phi = after[0] @ systems[0].A
    G = symmetric(
        sum((after[k] @ systems[k].B @ Rinv @ systems[k].B.T @ after[k].T for k in range(N)), np.zeros((d, d)))
    )
    _check_reachable(G, f"in {N} steps")
    Ginv = np.linalg.inv(G)
    H = np.stack([Rinv @ systems[k].B.T @ after[k].T @ Ginv for k in range(N)])
    P, Q = [np.eye(d)], [np.zeros((d, d))]
    for k, s in enumerate(systems):
        P.append(s.A @ P[-1])
        Q.append(s.A @ Q[-1] + s.B @ H[k])
    return Reach(Phi, G, np.stack(P), np.stack(Q), H, np.arange(N + 1, dtype=float), R, False)


def _gramian(A: np.ndarray, BRB: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    """e^{At} and ∫₀ᵗ e^{A(t−τ)} BR⁻¹Bᵀ e^{Aᵀ(t−τ)} dτ by one matrix exponential (Van Loan 1978)."""
    d = A.shape[0]
    block = np.block([[-A, BRB], [np.zeros((d, d)), A.T]]) * t
    E = scipy.linalg.expm(block)
    transition = E[d:, d:].T
    return transition, symmetric(transition @ E[:d, d:])


def continuous_reach(A: np.ndarray, B: np.ndarray, R: np.ndarray, horizon: float, steps: int) -> Reach:
    """The :class:`Reach` of ``ẋ = Ax + Bu`` on [0, ``horizon``], reported at ``steps`` + 1 times."""
    d = A.shape[0]
    Rinv = np.linalg.inv(R)
    BRB = B @ Rinv @ B.T
    times = np.linspace(0.0, horizon, steps + 1)
    Phi, G = _gramian(A, BRB, horizon)
    _check_reachable(G, f"in time {horizon:g}")
    Ginv = np.linalg.inv(G)
    P, Q, H = [], [], []
    for t in times:
        e_t, G_t = _gramian(A, BRB, t) if t > 0 else (np.eye(d), np.zeros((d, d)))
        rest = scipy.linalg.expm(A.T * (horizon - t))  # e^{Aᵀ(T−t)}
        P.append(e_t)
        Q.append(G_t @ rest @ Ginv)
        H.append(Rinv @ B.T @ rest @ Ginv)
    return Reach(Phi, G, np.stack(P), np.stack(Q), np.stack(H[:-1]), times, R, True)


@dataclass(frozen=True)
class AffinePolicy:
    """``u_k = gains[k] (x_k − means[k]) + feedforward[k]``; the state's law at step k is
    N(means[k], covariances[k])."""

    gains: np.ndarray  # (N, m, d)
    feedforward: np.ndarray  # (N, m)
    means: np.ndarray  # (N+1, d)
    covariances: np.ndarray  # (N+1, d, d)

    def controls(self, step: int, states: np.ndarray) -> np.ndarray:
        return (states - self.means[step]) @ self.gains[step].T + self.feedforward[step]


@dataclass(frozen=True)
class SamplePolicy:
    """Each initial sample's path: ``states`` (N+1, n, d) and ``controls`` (N, n, m).

    Where the plan sends a sample's mass to one target point (equal counts and weights: the
    LP's optimum is a permutation), ``states[N]`` are target points; where it splits a sample's
    mass, ``states[N]`` is the barycentre of the points it goes to (the barycentric projection)
    and the paths' energy is at most the cost."""

    states: np.ndarray
    controls: np.ndarray

    def controls_at(self, step: int, states: np.ndarray) -> np.ndarray:
        """The input of the path whose state at ``step`` is nearest each of ``states``."""
        from scipy.spatial import cKDTree

        _, nearest = cKDTree(self.states[step]).query(states)
        return self.controls[step][nearest]


@dataclass(frozen=True)
class SteeringResult:
    cost: float  # E Σ u_kᵀ R u_k (discrete), E ∫ uᵀ R u dt (continuous)
    method: str
    times: np.ndarray
    policy: AffinePolicy | SamplePolicy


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


def steer_samples(reach: Reach, initial: Empirical, target: Empirical) -> SteeringResult:
    """The exact LP on the reduced cost ``|G^{−1/2}x_N − G^{−1/2}Φx_0|²`` (POT), each initial
    sample sent to its plan's barycentre of target points (a target point where the plan does not
    split it), and the least-energy path of each."""
    plan = exact_plan(
        Empirical(reach.reduce(initial.points, True), initial.weights),
        Empirical(reach.reduce(target.points, False), target.weights),
    )
    ends = (plan.plan @ target.points) / initial.weights[:, None]
    states, controls = reach.paths(initial.points, ends)
    return SteeringResult(plan.squared_distance, "lp", reach.times, SamplePolicy(states, controls))
