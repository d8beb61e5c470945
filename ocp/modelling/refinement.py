r"""Problem 1.3: refining a model's output map by the Brenier map of its prediction error.

Given the model's predicted output PDF :math:`\hat\eta` and the measured one :math:`\eta` at the
same physical time, the Brenier map :math:`\beta` with :math:`\eta=\beta_\sharp\hat\eta` corrects
the output: the refined model keeps its state equation and outputs
:math:`\hat y = \beta\circ\hat h(\hat x)` (Halder & Bhattacharya, eq. (24)). For Gaussians
:math:`\beta(y)=\mu+\Gamma(y-\hat\mu)`, so a linear output map :math:`\hat h(x) = Cx + c` refines to

.. math:: \beta\circ\hat h(x) = (\Gamma C)\,x + \mu + \Gamma(c-\hat\mu),

and the synthetic-time path between prediction and measurement is McCann's interpolant
(the paper's Theorem 2), along which :math:`W(s)=s\,W`. For any other densities β is computed on a
grid (:mod:`ocp.maps`) and the refined output map is the composition y = β(h(x)), evaluable at any
state; the path's frames are the displacement interpolation of the grid map.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ocp.core.grid_map import GridMap
from ocp.errors import UnsupportedCombination
from ocp.modelling.outputs import (
    AffineCorrection,
    ComposedOutput,
    EntropicCorrection,
    FunctionOutput,
    GridCorrection,
    LinearOutput,
)
from ocp.static import StaticTransportProblem
from ocp.transport.discrete import Empirical, exact_squared_distance
from ocp.transport.distances import BrenierResult, DiscreteMap, Measure, brenier, wasserstein
from ocp.transport.entropic import EntropicMap, EntropicResult
from ocp.transport.gaussian import Gaussian, GaussianMap, bures_squared


@dataclass(frozen=True)
class GridPathPoint:
    """The displacement interpolant of a grid map at ``s`` (W(s) = s W)."""

    s: float
    distance_from_source: float
    distance_to_target: float
    density: np.ndarray


@dataclass(frozen=True)
class Refinement:
    """Problem 1.3's answer: the Brenier map β from the predicted to the measured output density, W
    before and after, the refined output map β ∘ h and the displacement interpolation."""

    map: GaussianMap | DiscreteMap | GridMap | EntropicMap
    distance_before: float
    distance_after: float  # W(β♯prediction, measurement): 0 up to rounding for Gaussians
    refined_output_map: LinearOutput | ComposedOutput | None
    path: list
    brenier: BrenierResult | None = None  # the closed-form or sample result, when not on a grid
    entropic: EntropicResult | None = None  # the entropic map's solve, with method entropic


def refine(
    prediction: Measure,
    measurement: Measure,
    output_map: LinearOutput | FunctionOutput | None,
    steps: list[float],
) -> Refinement:
    """β by the closed form (Gaussians) or the exact LP between samples."""
    result = brenier(prediction, measurement, steps)
    if isinstance(result.map, GaussianMap):
        assert isinstance(prediction, Gaussian) and isinstance(measurement, Gaussian)
        corrected = prediction.pushforward(result.map.matrix, result.map.offset)
        after = float(np.sqrt(bures_squared(corrected, measurement)))
    else:
        after = wasserstein(result.map.pushforward(), measurement).distance
    return Refinement(result.map, result.distance, after, _refined(result.map, output_map), result.path, result)


#: ``distance_after`` of a grid map by the exact LP up to this many cells (32²: ≈ 0.3 s)
EXACT_AFTER_CELLS = 1024


def refine_on_grid(
    problem: StaticTransportProblem, grid_map: GridMap, output_map: LinearOutput | FunctionOutput | None, steps
) -> Refinement:
    """The refinement by a map computed on a grid (``grid_map``, from :func:`ocp.maps.solve` on
    ``problem``). ``distance_after`` is W₂ between the push-forward of the prediction on the grid
    (:meth:`~ocp.maps.GridMap.pushforward`) and the measurement: by the exact LP between their cell
    masses on grids of at most ``EXACT_AFTER_CELLS`` cells, by the back-and-forth method on larger
    ones, between the same cell masses (no sub-cells: the two densities are close, and sub-cells
    would measure the grid's bias of the push-forward at up to 2¹⁸ sub-cells, 8–13 s at 64², where
    the LP of the small grids does not)."""
    w = float(np.sqrt(max(grid_map.squared_distance, 0.0)))
    pushed = grid_map.pushforward()
    if problem.grid.size <= EXACT_AFTER_CELLS:
        x = problem.grid.centres
        after = exact_squared_distance(
            Empirical.from_masses(x, pushed.ravel()), Empirical.from_masses(x, problem.target.ravel())
        )
    else:
        from ocp.static import StaticSolver

        after = StaticSolver(subcells=1)(StaticTransportProblem(problem.grid, pushed, problem.target)).squared_distance
    path = [GridPathPoint(s, s * w, (1 - s) * w, grid_map.frame(s).density) for s in steps]
    return Refinement(grid_map, w, float(np.sqrt(max(after, 0.0))), _refined(grid_map, output_map), path)


#: the distances of an entropic refinement by the exact LP on at most this many points per side
#: (a seeded random subset of larger samples: 2000² in about a second)
EXACT_POINTS = 2000


def subsampled_distance(a: Empirical, b: Empirical, points: int = EXACT_POINTS, seed: int = 0) -> float:
    """W₂ by the exact LP between ``a`` and ``b``, each a seeded random subset of at most
    ``points`` of its points (weights renormalised) when larger."""
    rng = np.random.default_rng(seed)

    def cut(m: Empirical) -> Empirical:
        if len(m.points) <= points:
            return m
        keep = rng.choice(len(m.points), points, replace=False)
        return Empirical(m.points[keep], m.weights[keep] / m.weights[keep].sum())

    return float(np.sqrt(max(exact_squared_distance(cut(a), cut(b)), 0.0)))


def refine_entropic(
    prediction: Empirical,
    measurement: Empirical,
    result: EntropicResult,
    output_map: LinearOutput | FunctionOutput | None,
    steps: list[float],
) -> Refinement:
    """The refinement by the entropic map ``result`` (from :func:`ocp.transport.entropic.entropic_map`
    on the pair): ``distance_before`` W₂(prediction, measurement) and ``distance_after``
    W₂(T_ε♯prediction, measurement), both by the exact LP (:func:`subsampled_distance`); the path's
    W(s) = s·W of the map's own cost."""
    from ocp.transport.distances import DiscretePathPoint

    before = subsampled_distance(prediction, measurement)
    pushed = Empirical(result.map.evaluate(prediction.points), prediction.weights)
    after = subsampled_distance(pushed, measurement)
    w = float(np.sqrt(max(result.squared_distance, 0.0)))
    path = [DiscretePathPoint(s, s * w, (1 - s) * w) for s in steps]
    return Refinement(result.map, before, after, _refined(result.map, output_map), path, entropic=result)


def _refined(bmap, output_map):
    if output_map is None:
        return None
    if isinstance(bmap, GaussianMap):
        if isinstance(output_map, LinearOutput):
            gamma = bmap.matrix
            return LinearOutput(gamma @ output_map.C, bmap.offset + gamma @ output_map.offset)
        return ComposedOutput(output_map, AffineCorrection(bmap.matrix, bmap.offset))
    if isinstance(bmap, GridMap):
        return ComposedOutput(output_map, GridCorrection(bmap.grid, bmap.images))
    if isinstance(bmap, EntropicMap):
        return ComposedOutput(output_map, EntropicCorrection(bmap))
    raise UnsupportedCombination(
        "a refined output map β∘h needs β defined everywhere: the affine map of two Gaussians, or a map "
        "on a grid (give method and grid), or the entropic map of samples (method entropic); the exact LP "
        "between samples gives β at the samples only",
        loc=("output_map",),
    )
