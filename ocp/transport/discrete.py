r"""Exact optimal transport between discrete (weighted point) measures.

For :math:`\alpha=\sum_i a_i\delta_{x_i}` and :math:`\beta=\sum_j b_j\delta_{y_j}` the squared
2-Wasserstein distance is the value of the linear program

.. math:: W_2^2 = \min_{P\ge0,\;P\mathbf 1=a,\;P^\top\mathbf 1=b}\;\sum_{ij}P_{ij}\|x_i-y_j\|^2,

solved exactly by POT's network simplex (``ot.emd``, Bonneel et al. 2011). In one dimension
the optimal plan is monotone and :math:`W_2^2=\int_0^1|F^{-1}(t)-G^{-1}(t)|^2dt` is evaluated
exactly from the sorted samples (``ot.wasserstein_1d``), in :math:`O(n\log n)`.

The barycentric projection :math:`T(x_i) = \sum_j P_{ij}y_j / a_i` of an optimal plan is the
discrete stand-in for the Brenier map; it is exact (a permutation) when the plan is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ocp.errors import DomainError, SolverFailure

#: Network-simplex iteration cap; ample for the service's sample limits (the default of
#: POT, 1e5, is too small beyond a few hundred points and returns a non-optimal plan).
EMD_MAX_ITERATIONS = 100_000_000


@dataclass(frozen=True)
class Empirical:
    """Weighted points: ``points`` (n, d), ``weights`` (n,) positive and summing to 1."""

    points: np.ndarray
    weights: np.ndarray

    @property
    def dim(self) -> int:
        return int(self.points.shape[1])

    @classmethod
    def from_masses(cls, points: np.ndarray, masses: np.ndarray | None = None) -> Empirical:
        """Normalise non-negative masses (equal ones when ``None``) and drop zero-mass points."""
        points = np.asarray(points, dtype=float)
        if masses is None:
            masses = np.ones(points.shape[0])
        masses = np.asarray(masses, dtype=float)
        keep = masses > 0
        masses = masses[keep]
        return cls(points[keep], masses / masses.sum())


@dataclass(frozen=True)
class DiscretePlan:
    squared_distance: float
    plan: np.ndarray  # (n, m), rows sum to the source weights


def _emd(source: Empirical, target: Empirical, want_plan: bool):
    import ot  # 1.5 s of imports (scipy.stats among them): not at the service's start

    cost = ot.dist(source.points, target.points)  # squared Euclidean
    if not np.all(np.isfinite(cost)):
        raise DomainError("squared distances between the points overflow; rescale the coordinates")
    plan, log = ot.emd(source.weights, target.weights, cost, numItermax=EMD_MAX_ITERATIONS, log=True)
    if log.get("warning"):
        raise SolverFailure(f"the exact transport LP stopped early: {log['warning']}")
    return float(log["cost"]), (plan if want_plan else None)


def exact_squared_distance(source: Empirical, target: Empirical) -> float:
    """W₂² between weighted points by the exact LP (see the module's formula).

    Parameters
    ----------
    source, target : Empirical
        (n, d) and (m, d) points with weights summing to 1.
    """
    return _emd(source, target, want_plan=False)[0]


def exact_plan(source: Empirical, target: Empirical) -> DiscretePlan:
    """The optimal plan of the exact LP and its value.

    Returns
    -------
    DiscretePlan
        ``plan`` (n, m), rows summing to the source weights, columns to the target's.
    """
    value, plan = _emd(source, target, want_plan=True)
    return DiscretePlan(value, plan)


def quantile_squared_distance(source: Empirical, target: Empirical) -> float:
    """Exact W₂² of two weighted 1-D measures from their quantile functions."""
    import ot

    return float(ot.wasserstein_1d(source.points[:, 0], target.points[:, 0], source.weights, target.weights, p=2))


def barycentric_images(source: Empirical, target: Empirical, plan: np.ndarray) -> np.ndarray:
    """``T(x_i) = Σ_j P_ij y_j / a_i`` for every source point (n, d)."""
    return (plan @ target.points) / source.weights[:, None]
