r"""Problem 1.1: affine state feedback that realises a density map over each horizon.

For :math:`x_{j+1} = A_j x_j + B_j u_j` with :math:`x_j\sim\eta_j=\mathcal N(\mu_j,\Sigma_j)`
and the target :math:`\eta_{j+1}`, a feedback :math:`u_j = K_j x_j + \kappa_j` makes the closed
loop the affine map :math:`x\mapsto Gx+g` when

.. math:: A_j + B_jK_j = G, \qquad B_j\kappa_j = g .

Solvable iff both right-hand sides :math:`G-A_j` and :math:`g` lie in :math:`\operatorname{Im}B_j`,
i.e. :math:`(I-B_jB_j^+)(G-A_j)=0` and :math:`(I-B_jB_j^+)g=0`; then every solution is
:math:`K_j = B_j^+(G-A_j) + (I-B_j^+B_j)R`, :math:`\kappa_j = B_j^+g + (I-B_j^+B_j)r`
(Halder & Bhattacharya, Theorem 1, with the projector on the free part corrected to
:math:`I-B^+B`), unique iff :math:`B_j` has full column rank. The minimum-norm solution
(:math:`R=0,\ r=0`) is returned; when no solution exists it is the least-squares one.

Which map :math:`(G, g)` is realised depends on the objective:

``transport``
    the paper's: minimise :math:`\mathbb E\|x_{j+1}-x_j\|^2`; the Brenier map
    :math:`G=\Gamma_j`, :math:`g=\mu_{j+1}-\Gamma_j\mu_j` (the paper's :math:`\gamma_j=\mu_{j+1}-\mu_j`
    is a slip).
``control_energy``
    minimise :math:`\mathbb E\|u_j\|^2`. When :math:`B_j` has full row rank,
    :math:`u = B^+(x_{j+1}-Ax)` and :math:`\mathbb E\|u\|^2=\mathbb E\|L^{-1}(x_{j+1}-Ax)\|^2` with
    :math:`L=(BB^\top)^{1/2}`: an optimal transport problem between :math:`L^{-1}Ax` and
    :math:`L^{-1}x_{j+1}`, whose Brenier map gives :math:`G = L\,T\,L^{-1}A`. For
    :math:`BB^\top\propto I` this is :math:`T_{A\Sigma A^\top\to\Sigma'}A`. When :math:`B_j` is
    rank deficient the map :math:`T_{A\Sigma A^\top\to\Sigma'}A` is used (it moves each state
    least after the drift) and then tested for existence like any other.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from ocp.core.linalg import psd_power
from ocp.errors import DomainError, NoBrenierMap
from ocp.transport.gaussian import Gaussian, brenier_matrix, bures_squared

Objective = Literal["transport", "control_energy"]

#: Relative tolerance of the existence test ‖(I − BB⁺)(G − A)‖ ≤ tol · (‖G‖ + ‖A‖).
EXISTENCE_TOLERANCE = 1e-9


#: An existing feedback must reproduce the target to this fraction of the densities' spread.
ACCURACY_TOLERANCE = 1e-6


def _spread(*gs: Gaussian) -> float:
    return sum(float(np.sqrt(max(np.trace(g.cov), 0.0)) + np.linalg.norm(g.mean)) for g in gs)


@dataclass(frozen=True)
class LinearSystem:
    """``x⁺ = A x + B u``; ``A`` (d, d), ``B`` (d, m)."""

    A: np.ndarray
    B: np.ndarray


@dataclass(frozen=True)
class FeedbackHorizon:
    """One horizon of Problem 1.1 for Gaussian targets: the affine feedback u = Kx + κ, its closed
    loop, whether it exists and is unique, its residuals and costs."""

    index: int
    exists: bool
    unique: bool
    gain: np.ndarray  # K (m, d)
    feedforward: np.ndarray  # κ (m,)
    closed_loop_matrix: np.ndarray  # A + B K
    closed_loop_offset: np.ndarray  # B κ
    residual: float  # W₂(closed-loop push-forward of η_j, η_{j+1})
    gain_residual: float  # ‖(I − BB⁺)(G − A)‖_F
    feedforward_residual: float  # ‖(I − BB⁺) g‖
    transport_cost: float  # E‖x_{j+1} − x_j‖² under the closed loop
    control_energy: float  # E‖u_j‖²
    objective: Objective

    @property
    def cost(self) -> float:
        return self.transport_cost if self.objective == "transport" else self.control_energy


def _target_map(system: LinearSystem, source: Gaussian, target: Gaussian, objective: Objective):
    A, B = system.A, system.B
    if objective == "transport":
        gamma = brenier_matrix(source.cov, target.cov)
        return gamma, target.mean - gamma @ source.mean
    d = A.shape[0]
    if np.linalg.matrix_rank(B) == d:
        root = psd_power(B @ B.T, 0.5)
        root_inv = np.linalg.inv(root)
    else:
        root = root_inv = np.eye(d)
    drift = Gaussian(root_inv @ A @ source.mean, root_inv @ A @ source.cov @ A.T @ root_inv.T)
    goal = Gaussian(root_inv @ target.mean, root_inv @ target.cov @ root_inv.T)
    t = brenier_matrix(drift.cov, goal.cov)
    G = root @ t @ root_inv @ A
    return G, target.mean - G @ source.mean


def solve_horizon(
    index: int, system: LinearSystem, source: Gaussian, target: Gaussian, objective: Objective
) -> FeedbackHorizon:
    r"""One horizon of Problem 1.1: the affine feedback :math:`u = Kx + \kappa` with
    :math:`A + BK = G` and :math:`B\kappa = g` for the map :math:`x \mapsto Gx + g` the objective
    calls for (the Brenier map for ``transport``; Halder & Bhattacharya, Sec. III), by least
    squares where B cannot reach it.

    Parameters
    ----------
    index : int
        j, the horizon from η_j to η_{j+1} (for messages and error locations).
    system : LinearSystem
        ``A`` (d, d), ``B`` (d, m).
    source, target : Gaussian
        η_j and η_{j+1}, d-dimensional.
    objective : {"transport", "control_energy"}

    Returns
    -------
    FeedbackHorizon
        ``gain`` (m, d), ``feedforward`` (m,), existence, uniqueness and residuals.
    """
    A, B = system.A, system.B
    try:
        G, g = _target_map(system, source, target, objective)
    except NoBrenierMap as exc:
        raise NoBrenierMap(f"horizon {index}: {exc.detail}", loc=("targets", index + 1)) from None
    B_pinv = np.linalg.pinv(B)
    K = B_pinv @ (G - A)
    kappa = B_pinv @ g
    leftover = np.eye(A.shape[0]) - B @ B_pinv
    gain_res = float(np.linalg.norm(leftover @ (G - A)))
    ff_res = float(np.linalg.norm(leftover @ g))
    exists = gain_res <= EXISTENCE_TOLERANCE * (np.linalg.norm(G) + np.linalg.norm(A)) and (
        ff_res
        <= EXISTENCE_TOLERANCE * (np.linalg.norm(g) + np.linalg.norm(target.mean) + np.linalg.norm(G @ source.mean))
    )
    M = A + B @ K
    m_off = B @ kappa
    achieved = source.pushforward(M, m_off)
    residual = float(np.sqrt(bures_squared(achieved, target)))
    if exists and residual > ACCURACY_TOLERANCE * _spread(source, target):
        raise DomainError(
            f"horizon {index}: the feedback exists but cannot be computed accurately in floating "
            f"point (the closed loop misses the target by W₂ = {residual:.3g} through cancellation; "
            "A and B are far larger than the densities): rescale the state",
            loc=("systems",),
        )
    step = M - np.eye(A.shape[0])
    transport = float(np.sum((achieved.mean - source.mean) ** 2) + np.trace(step @ source.cov @ step.T))
    u_mean = K @ source.mean + kappa
    energy = float(u_mean @ u_mean + np.trace(K @ source.cov @ K.T))
    return FeedbackHorizon(
        index=index,
        exists=bool(exists),
        unique=bool(np.linalg.matrix_rank(B) == B.shape[1]),
        gain=K,
        feedforward=kappa,
        closed_loop_matrix=M,
        closed_loop_offset=m_off,
        residual=residual,
        gain_residual=gain_res,
        feedforward_residual=ff_res,
        transport_cost=transport,
        control_energy=energy,
        objective=objective,
    )


def density_feedback(
    systems: Sequence[LinearSystem], targets: Sequence[Gaussian], objective: Objective = "transport"
) -> list[FeedbackHorizon]:
    """One :class:`FeedbackHorizon` per horizon j = 0..M−1; ``systems`` has M entries or one."""
    horizons = len(targets) - 1
    if horizons < 1:
        raise DomainError("at least two targets (η_0 and η_1) are needed", loc=("targets",))
    if len(systems) not in (1, horizons):
        raise DomainError(f"give one system or one per horizon ({horizons}), not {len(systems)}", loc=("systems",))
    return [
        solve_horizon(j, systems[j if len(systems) > 1 else 0], targets[j], targets[j + 1], objective)
        for j in range(horizons)
    ]
