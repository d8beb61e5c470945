r"""Optimal transport between Gaussian densities in closed form.

For :math:`\eta_0 = \mathcal N(\mu_0, \Sigma_0)` and :math:`\eta_1 = \mathcal N(\mu_1, \Sigma_1)`
on :math:`\mathbb R^d`:

* the squared 2-Wasserstein distance is the Bures formula

  .. math:: W_2^2 = \|\mu_0-\mu_1\|^2 + \operatorname{tr}\Sigma_0 + \operatorname{tr}\Sigma_1
            - 2\operatorname{tr}\big(\Sigma_1^{1/2}\Sigma_0\Sigma_1^{1/2}\big)^{1/2},

  defined for every pair of PSD covariances;
* the Brenier (optimal transport) map is affine, :math:`x \mapsto \mu_1 + \Gamma(x-\mu_0)` with

  .. math:: \Gamma = \Sigma_1^{1/2}\big(\Sigma_1^{1/2}\Sigma_0\Sigma_1^{1/2}\big)^{-1/2}\Sigma_1^{1/2}

  (Halder & Bhattacharya eq. (13); Olkin & Pukelsheim 1982; Knott & Smith 1984), the inverse
  root being Moore–Penrose. It pushes :math:`\eta_0` onto :math:`\eta_1` exactly when
  :math:`\ker\Sigma_0 \cap \operatorname{Im}\Sigma_1 = \{0\}`, i.e. when
  :math:`\operatorname{rank}(\Sigma_1^{1/2}\Sigma_0\Sigma_1^{1/2}) = \operatorname{rank}\Sigma_1`;
  otherwise the source is flat in a direction the target spreads into and no map exists.
  The paper writes the offset as :math:`\mu_1-\mu_0`; the map's offset is
  :math:`\mu_1-\Gamma\mu_0`.
* McCann's displacement interpolant at :math:`s\in[0,1]` is Gaussian with mean
  :math:`(1-s)\mu_0+s\mu_1` and covariance :math:`T_s\Sigma_0T_s`, :math:`T_s=(1-s)I+s\Gamma`,
  and :math:`W(\eta_0,\eta_s)=s\,W(\eta_0,\eta_1)` (Villani 2003; the paper's Section II.E).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ocp.core.linalg import psd_power, psd_rank, symmetric
from ocp.errors import NoBrenierMap


@dataclass(frozen=True)
class Gaussian:
    """``N(mean, cov)``; ``mean`` shape (d,), ``cov`` symmetric PSD shape (d, d)."""

    mean: np.ndarray
    cov: np.ndarray

    @property
    def dim(self) -> int:
        return int(self.mean.shape[0])

    def pushforward(self, matrix: np.ndarray, offset: np.ndarray) -> Gaussian:
        """The law of ``matrix @ x + offset`` for ``x ~ self``."""
        return Gaussian(matrix @ self.mean + offset, symmetric(matrix @ self.cov @ matrix.T))


@dataclass(frozen=True)
class GaussianMap:
    """The affine Brenier map ``x ↦ matrix @ x + offset`` = ``μ1 + Γ (x − μ0)``."""

    matrix: np.ndarray  # Γ, symmetric PSD
    offset: np.ndarray  # μ1 − Γ μ0
    squared_distance: float

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return x @ self.matrix.T + self.offset


def bures_squared(source: Gaussian, target: Gaussian) -> float:
    """Squared 2-Wasserstein distance between two Gaussians (clipped at 0 against rounding)."""
    root_t = psd_power(target.cov, 0.5)
    cross = psd_power(root_t @ source.cov @ root_t, 0.5)
    w2 = float(np.sum((source.mean - target.mean) ** 2)) + float(
        np.trace(source.cov) + np.trace(target.cov) - 2.0 * np.trace(cross)
    )
    return max(w2, 0.0)


def brenier_matrix(source_cov: np.ndarray, target_cov: np.ndarray) -> np.ndarray:
    """Γ with Γ Σ0 Γ = Σ1, symmetric PSD; raises :class:`NoBrenierMap` when none exists."""
    root_t = psd_power(target_cov, 0.5)
    middle = root_t @ source_cov @ root_t
    if psd_rank(middle) != psd_rank(target_cov):
        raise NoBrenierMap(
            "the source covariance is singular (to working precision) in a direction the target covariance spreads "
            "into (ker Σ0 ∩ Im Σ1 ≠ {0}), so no map pushes the source Gaussian onto the target; "
            "a Wasserstein distance is still defined"
        )
    return symmetric(root_t @ psd_power(middle, -0.5) @ root_t)


def brenier_map(source: Gaussian, target: Gaussian) -> GaussianMap:
    r""":math:`T(x) = \mu_1 + \Gamma (x - \mu_0)`, Γ from :func:`brenier_matrix`, with W₂²."""
    gamma = brenier_matrix(source.cov, target.cov)
    return GaussianMap(gamma, target.mean - gamma @ source.mean, bures_squared(source, target))


def mccann(source: Gaussian, gamma: np.ndarray, target_mean: np.ndarray, s: float) -> Gaussian:
    """Displacement interpolant at ``s`` along the map ``μ1 + Γ(x − μ0)``."""
    t_s = (1.0 - s) * np.eye(source.dim) + s * gamma
    return Gaussian((1.0 - s) * source.mean + s * target_mean, symmetric(t_s @ source.cov @ t_s))


@dataclass(frozen=True)
class PathPoint:
    """One point of a geodesic at synthetic time ``s``.

    The distances are the costs of the optimal couplings along the path: ``x_s = T_s x_0``
    and ``x_1 = Γ x_0`` are gradients of convex quadratics of ``x_0`` (``T_s`` and ``Γ``
    commute), so ``(x_0, x_s)`` and ``(x_s, x_1)`` are optimal and their mean squared
    displacements are W². This avoids the cancellation of the Bures formula near
    identical Gaussians (≈1e-7 absolute at s = 0); ``s·W`` is a property, not an input.
    """

    s: float
    distance_from_source: float
    distance_to_target: float
    gaussian: Gaussian


def _coupling_cost(cov: np.ndarray, left: np.ndarray, right: np.ndarray, mean_gap: np.ndarray) -> float:
    """E‖(left − right)(x − μ)‖² + ‖mean_gap‖² for x ~ N(μ, cov)."""
    diff = left - right
    return float(np.trace(diff @ cov @ diff.T) + mean_gap @ mean_gap)


def geodesic(source: Gaussian, target: Gaussian, steps: list[float]) -> tuple[GaussianMap, list[PathPoint]]:
    """The Brenier map and McCann's interpolants at each ``s`` in ``steps``."""
    bmap = brenier_map(source, target)
    eye = np.eye(source.dim)
    path = []
    for s in steps:
        g = mccann(source, bmap.matrix, target.mean, s)
        t_s = (1.0 - s) * eye + s * bmap.matrix
        path.append(
            PathPoint(
                s,
                float(np.sqrt(_coupling_cost(source.cov, t_s, eye, g.mean - source.mean))),
                float(np.sqrt(_coupling_cost(source.cov, bmap.matrix, t_s, target.mean - g.mean))),
                g,
            )
        )
    return bmap, path
