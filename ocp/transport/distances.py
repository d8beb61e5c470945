"""Wasserstein distances and Brenier maps for any pair of supported measures.

Which formula is used for which pair (and reported as ``method``):

================================  ==========================================  ===================
source × target                   computation                                 ``method``
================================  ==========================================  ===================
Gaussian × Gaussian               Bures closed form, affine Brenier map       gaussian_closed_form
grid × grid                       cell centres weighted by cell mass, exact   grid
Gaussian × grid                   Gaussian rasterised on that grid, as above  grid
samples × samples/grid, d = 1     quantile functions, exact                   quantile_1d
samples × samples/grid, d > 1     network-simplex LP, exact                   exact_lp
Gaussian × samples                refused: no exact method                    —
================================  ==========================================  ===================
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ocp.core.grid import GridDensity, gaussian_on_grid
from ocp.errors import DomainError, UnsupportedCombination
from ocp.transport import discrete, gaussian
from ocp.transport.gaussian import Gaussian, GaussianMap, PathPoint

Measure = Gaussian | discrete.Empirical | GridDensity

GAUSSIAN_CLOSED_FORM = "gaussian_closed_form"
EXACT_LP = "exact_lp"
QUANTILE_1D = "quantile_1d"
GRID = "grid"


@dataclass(frozen=True)
class DistanceResult:
    """W₂² by the method that computed it (closed form, exact LP, quantiles, grid engine)."""

    squared_distance: float
    method: str

    @property
    def distance(self) -> float:
        return float(np.sqrt(self.squared_distance))


@dataclass(frozen=True)
class DiscreteMap:
    """Barycentric projection of an optimal plan: ``images[i]`` is where ``points[i]`` goes."""

    points: np.ndarray
    images: np.ndarray
    weights: np.ndarray  # the source weights, carried by the images
    squared_distance: float

    def pushforward(self) -> discrete.Empirical:
        return discrete.Empirical(self.images, self.weights)


@dataclass(frozen=True)
class DiscretePathPoint:
    """Displacement interpolation of an optimal plan at ``s``.

    The interpolant moves mass ``P_ij`` to ``(1−s)x_i + s y_j``; its distances to the
    end points are exactly ``s·W`` and ``(1−s)·W`` (restrictions of an optimal plan are
    optimal), which is what is reported.
    """

    s: float
    distance_from_source: float
    distance_to_target: float


@dataclass(frozen=True)
class BrenierResult:
    """A Brenier map (Gaussians: affine; samples: the plan's barycentric projection), W₂ and the
    displacement interpolation along it."""

    map: GaussianMap | DiscreteMap
    distance: float
    path: list[PathPoint] | list[DiscretePathPoint]
    method: str


def _dim(m: Measure) -> int:
    return m.grid.dim if isinstance(m, GridDensity) else m.dim


def _as_discrete(m: Measure, other: Measure) -> discrete.Empirical:
    if isinstance(m, discrete.Empirical):
        return m
    if isinstance(m, GridDensity):
        return discrete.Empirical.from_masses(m.grid.centres, m.cell_masses())
    if isinstance(other, GridDensity):
        return _as_discrete(gaussian_on_grid(m.mean, m.cov, other.grid), other)
    raise UnsupportedCombination(
        "a Gaussian can be compared with another Gaussian (closed form) or with a grid "
        "density (rasterised on its grid), but not with samples: no exact method exists; "
        "give the Gaussian as samples or both on a grid"
    )


def _check_dims(source: Measure, target: Measure) -> None:
    if _dim(source) != _dim(target):
        raise DomainError(
            f"source is {_dim(source)}-dimensional but target is {_dim(target)}-dimensional",
            loc=("target",),
        )


def _discrete_method(source: Measure, target: Measure) -> str:
    if isinstance(source, (Gaussian, GridDensity)) and isinstance(target, (Gaussian, GridDensity)):
        return GRID
    return QUANTILE_1D if _dim(source) == 1 else EXACT_LP


def wasserstein(source: Measure, target: Measure) -> DistanceResult:
    """W₂² between two measures: the Bures formula for two Gaussians, the quantile formula in
    1-D, the exact LP otherwise (grid densities as their cell masses at the cell centres; a
    Gaussian against a grid density rasterised on its grid; a Gaussian against samples is
    refused with :class:`UnsupportedCombination`).

    Parameters
    ----------
    source, target : Gaussian, Empirical or GridDensity
        Of one dimension d.

    Returns
    -------
    DistanceResult
        ``squared_distance`` and the ``method`` that computed it.
    """
    _check_dims(source, target)
    if isinstance(source, Gaussian) and isinstance(target, Gaussian):
        return DistanceResult(gaussian.bures_squared(source, target), GAUSSIAN_CLOSED_FORM)
    method = _discrete_method(source, target)
    a, b = _as_discrete(source, target), _as_discrete(target, source)
    if a.dim == 1:
        return DistanceResult(discrete.quantile_squared_distance(a, b), method)
    return DistanceResult(discrete.exact_squared_distance(a, b), method)


def brenier(source: Measure, target: Measure, steps: list[float]) -> BrenierResult:
    """The Brenier map from ``source`` to ``target`` and the displacement interpolation at
    ``steps`` (s in [0, 1]): affine for Gaussians, the LP's barycentric map for points.

    Returns
    -------
    BrenierResult
        The map, W, the path at ``steps`` and the method.
    """
    _check_dims(source, target)
    if isinstance(source, Gaussian) and isinstance(target, Gaussian):
        bmap, path = gaussian.geodesic(source, target, steps)
        return BrenierResult(bmap, float(np.sqrt(bmap.squared_distance)), path, GAUSSIAN_CLOSED_FORM)
    method = _discrete_method(source, target)
    a, b = _as_discrete(source, target), _as_discrete(target, source)
    plan = discrete.exact_plan(a, b)
    w = float(np.sqrt(max(plan.squared_distance, 0.0)))
    dmap = DiscreteMap(a.points, discrete.barycentric_images(a, b, plan.plan), a.weights, plan.squared_distance)
    discrete_path = [DiscretePathPoint(s, s * w, (1.0 - s) * w) for s in steps]
    return BrenierResult(dmap, w, discrete_path, EXACT_LP if method == QUANTILE_1D else method)
