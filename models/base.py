"""What the requests of every area share: the base model that forbids unknown fields, a pair of
densities put on a grid, synthetic times and evaluation points; and the response types of maps and
solver reports that several areas return.
"""

from __future__ import annotations

import math
from enum import StrEnum
from typing import TYPE_CHECKING, Annotated, Any, ClassVar, Literal

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PlainSerializer,
    PlainValidator,
    WithJsonSchema,
)

from models.arrays import (
    FiniteFloat,
    _cap_length,
    _cap_samples,
    encodable,
)
from models.densities import Grid
from models.encoding import _dump_grid_array
from ocp.core.report import Outcome
from ocp.transport.distances import DiscreteMap as OcpDiscreteMap
from ocp.transport.gaussian import GaussianMap, PathPoint

DEFAULT_STEPS = [0.0, 0.25, 0.5, 0.75, 1.0]


def _epsilon(value: Any) -> float | str:
    if value == "auto":
        return "auto"
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
        raise ValueError(f'epsilon must be a positive finite number or "auto", got {value!r}')
    return float(value)


#: ε of an entropic map: a number in the units of ½|x − y|², or ``"auto"`` (chosen from the data);
#: one validator, so that an error names ``epsilon`` alone (not a member of a union)
Epsilon = Annotated[
    float | str,
    PlainValidator(_epsilon),
    WithJsonSchema({"anyOf": [{"type": "number", "exclusiveMinimum": 0}, {"type": "string", "enum": ["auto"]}]}),
]
EPSILON_DESCRIPTION = (
    'method entropic: the regularisation ε > 0 in the units of ½|x − y|², or "auto" (the default): chosen by '
    "hold-out from a ladder of fractions of the median cost (the answer's epsilon_choice says which and why)"
)
DEBIAS_DESCRIPTION = (
    "method entropic: the debiased map T − C + identity, C the source's entropic map onto itself (one more "
    "Sinkhorn solve): it keeps the push-forward's spread, which the plain map shrinks towards the mean — "
    "better for refined outputs; the plain map (false) is the gradient of a convex function"
)


MAX_GRID_AXES = 3  # geodesics, identification and simulation are on 1-, 2- or 3-D grids


def _grid_axes(grid, where: str) -> None:
    if grid.dim > MAX_GRID_AXES:
        raise ValueError(f"{where}: geodesics are computed on grids of 1 to {MAX_GRID_AXES} axes, not {grid.dim}")


Steps = Annotated[
    list[Annotated[FiniteFloat, Field(ge=0.0, le=1.0)]],
    Field(min_length=1, description="synthetic times s in [0, 1]"),
    _cap_length("max_path_steps", "number of path steps"),
]


class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid")


def _same_dim(a, b, a_name: str, b_name: str) -> None:
    if a.dim != b.dim:
        raise ValueError(f"{a_name} is {a.dim}-dimensional but {b_name} is {b.dim}-dimensional")


class RasterMethod(StrEnum):
    """How samples are put on the grid: ``auto`` (interpolate PDF values when the samples have
    them, else bin), ``interpolate`` (linear interpolation of the PDF values on the samples'
    support, as the paper), ``bin`` (each point's mass into its cell), ``kernel`` (Gaussian
    kernel density estimate)."""

    auto = "auto"
    interpolate = "interpolate"
    bin = "bin"
    kernel = "kernel"


class _GridPair(_Request):
    """Two densities (``source``, ``target``, or the fields ``_pair`` names) and an optional
    ``grid`` to put them on."""

    _pair: ClassVar[tuple[str, str]] = ("source", "target")
    if TYPE_CHECKING:  # the fields of the requests that use it
        grid: Grid | None

    def _densities(self):
        return tuple(getattr(self, name) for name in self._pair)

    def has_grid(self) -> bool:
        try:
            self.resolved_grid()
        except ValueError:
            return False
        return True

    def resolved_grid(self) -> Grid:
        if self.grid is not None:
            return self.grid
        grids = [d.grid for d in self._densities() if d.kind == "grid"]
        if len(grids) == 2 and grids[0] == grids[1]:
            return grids[0]
        a, b = self._pair
        raise ValueError(f"grid is required unless {a} and {b} are grid densities on the same grid")

    def _check_grid(self) -> Grid:
        a, b = self._densities()
        _same_dim(a, b, *self._pair)
        grid = self.resolved_grid()
        _grid_axes(grid, "grid")
        if grid.dim != a.dim:
            raise ValueError(f"the grid is {grid.dim}-dimensional but the densities are {a.dim}-dimensional")
        return grid

    def grid_values(self):
        """(ocp grid, first values, second values), each density put on the grid as documented."""
        from ocp.errors import DomainError

        grid = self.resolved_grid().to_ocp()
        values = {}
        for name in self._pair:
            rasterise = getattr(self, "rasterise", RasterMethod.auto)
            try:
                values[name] = (
                    getattr(self, name).on_grid(grid, rasterise.value, getattr(self, "bandwidth", None)).values
                )
            except DomainError as exc:
                raise type(exc)(f"{name}: {exc.detail}", (name, *exc.loc)) from None
        return grid, values[self._pair[0]], values[self._pair[1]]

    def grid_problem(self):
        """The pair on the grid as a :class:`~ocp.static.StaticTransportProblem`."""
        from ocp.static import StaticTransportProblem

        return StaticTransportProblem(*self.grid_values())


EvaluatePoints = Annotated[
    list[Annotated[list[FiniteFloat], Field(min_length=1)]],
    Field(min_length=1, description="points x at which to evaluate the map, n × d"),
    _cap_samples("number of points to evaluate"),
    encodable(list[list[float]]),
]


States = Annotated[
    list[Annotated[list[FiniteFloat], Field(min_length=1)]],
    Field(min_length=1, description="states x, n × d"),
    _cap_length("max_samples", "number of states"),
    encodable(list[list[float]]),
]

OutMatrix = list[list[float]]


OutVector = list[float]


def _l(a: np.ndarray) -> list:
    return np.asarray(a, dtype=float).tolist()


#: a numeric array on a grid: an ndarray (or nested lists) dumped as nested lists, or encoded
GridArray = Annotated[
    Any,
    PlainSerializer(_dump_grid_array),
    # the encoded form by reference: a generated client makes it a model (the component is added
    # to the OpenAPI document by service.app)
    WithJsonSchema({"anyOf": [{"type": "array", "items": {}}, {"$ref": "#/components/schemas/EncodedArray"}]}),
]


class AffineMap(BaseModel):
    """``y = matrix @ x + offset``."""

    kind: Literal["affine"] = "affine"
    matrix: OutMatrix
    offset: OutVector

    @classmethod
    def of(cls, matrix: np.ndarray, offset: np.ndarray) -> AffineMap:
        return cls(matrix=_l(matrix), offset=_l(offset))


class DiscreteMap(BaseModel):
    """The barycentric projection of the optimal plan: ``points[i]`` is carried to ``images[i]``;
    ``weights[i]`` is the (normalised) mass of ``points[i]``."""

    kind: Literal["discrete"] = "discrete"
    points: OutMatrix
    images: OutMatrix
    weights: OutVector

    @classmethod
    def of(cls, m: OcpDiscreteMap) -> DiscreteMap:
        return cls(points=_l(m.points), images=_l(m.images), weights=_l(m.weights))


class GridMap(BaseModel):
    """A map known at the cell centres of ``grid``: ``images[a]`` is the a-th coordinate of T(x)
    at every centre (nested following grid.shape); ``potential`` the convex u with T = ∇u where the
    method has one. Between centres T is interpolated multilinearly; a point outside the box the
    centres span takes the value at the nearest point of that box (coordinates clamped)."""

    kind: Literal["grid"] = "grid"
    grid: Grid
    images: GridArray = Field(description="d arrays nested following grid.shape")
    potential: GridArray | None = Field(None, description="the convex Brenier potential u at the cell centres")

    @classmethod
    def of(cls, m, grid: Grid) -> GridMap:
        """From an :class:`ocp.maps.GridMap`."""
        potential = None if m.potential is None else np.asarray(m.potential, float)
        return cls(grid=grid, images=np.asarray(m.images, float), potential=potential)


class EntropicCentre(BaseModel):
    """The source's entropic map onto itself at the same ε (the centre of a debiased map):
    C(x) = Σ_i a_i x_i c_i(x) / Σ_i a_i c_i(x), c_i(x) = exp((f_i − ½|x − x_i|²)/ε)."""

    points: GridArray = Field(description="x_i, the source's points, n × d")
    weights: GridArray = Field(description="a_i, the source's weights (summing to 1), n")
    potential: GridArray = Field(description="f_i, the source's self-transport potential, n")


class EntropicMap(BaseModel):
    """The entropic map of two samples (Pooladian & Niles-Weed 2021): T(x) = Σ_j w_j y_j e_j(x) /
    Σ_j w_j e_j(x), e_j(x) = exp((g_j − ½|x − y_j|²)/ε), with y_j = ``points``, w_j = ``weights``,
    g_j = ``potential`` and ε = ``epsilon`` — defined at every x (the gradient of the convex
    ε log Σ_j w_j exp((⟨x, y_j⟩ − ½|y_j|² + g_j)/ε)), so any client can evaluate it itself. With a
    ``centre`` C (``debias``) the map is T(x) − C(x) + x, C by the same formula on the centre's
    arrays."""

    kind: Literal["entropic"] = "entropic"
    points: GridArray = Field(description="y_j, the target's points, m × d")
    weights: GridArray = Field(description="w_j, the target's weights (summing to 1), m")
    potential: GridArray = Field(description="g_j, Sinkhorn's target potential, m (units of ½|x − y|²)")
    epsilon: float = Field(description="ε > 0, in the units of ½|x − y|²")
    centre: EntropicCentre | None = Field(
        None,
        description="debias: the source's map onto itself; the map is then T − C + identity",
        exclude_if=lambda v: v is None,
    )

    @classmethod
    def of(cls, m) -> EntropicMap:
        """From an :class:`ocp.transport.entropic.EntropicMap`."""
        c = m.centre
        centre = None
        if c is not None:
            centre = EntropicCentre(
                points=np.asarray(c.points, float),
                weights=np.asarray(c.weights, float),
                potential=np.asarray(c.potential, float),
            )
        return cls(
            points=np.asarray(m.points, float),
            weights=np.asarray(m.weights, float),
            potential=np.asarray(m.potential, float),
            epsilon=float(m.epsilon),
            centre=centre,
        )


class EpsilonChoiceReport(BaseModel):
    """How ``epsilon: "auto"`` chose ε: the rule, and each ε of its ladder with its score."""

    epsilon: float = Field(description="the ε chosen (units of ½|x − y|²)")
    rule: str = Field(description="the rule, in words")
    ladder: list[float] = Field(description="the ε tried, from the largest down (the ladder stops past the best)")
    scores: list[float] = Field(
        description="each ε's score: exact W₂² between the held-out source points pushed by the map fitted on the "
        "others and the held-out target points (lower is better)"
    )
    scale: float = Field(description="the median of ½|x − y|² over random pairs: the ladder's unit")
    fit_points: int = Field(description="source points the ladder's maps were fitted on")
    held_out_points: int = Field(description="source points held out to score them")

    @classmethod
    def of(cls, c) -> EpsilonChoiceReport:
        return cls(
            epsilon=c.epsilon,
            rule=c.rule,
            ladder=list(c.ladder),
            scores=list(c.scores),
            scale=c.scale,
            fit_points=c.fit_points,
            held_out_points=c.held_out_points,
        )


class SinkhornReport(BaseModel):
    """How the Sinkhorn solve of an entropic map ended."""

    converged: bool
    outcome: Outcome
    iterations: int = Field(description="Sinkhorn iterations at every ε of the ε-scaling (the choice's not counted)")
    marginal_error: float = Field(description="ℓ¹ error of the plan's marginals at the end (the tolerance's unit)")
    epsilon_stages: int = Field(description="regularisations solved, from the cost's scale down to ε (ε-scaling)")
    seconds: float = Field(description="the whole solve: the choice of ε included")
    centre_iterations: int | None = Field(
        None, description="debias: the iterations of the source's solve onto itself", exclude_if=lambda v: v is None
    )

    @classmethod
    def of(cls, r, seconds: float) -> SinkhornReport:
        s = r.solve
        return cls(
            converged=s.converged,
            outcome=s.report.outcome,
            iterations=s.report.iterations,
            marginal_error=s.marginal_error,
            epsilon_stages=s.stages,
            seconds=seconds,
            centre_iterations=None if r.centre is None else r.centre.report.iterations,
        )


#: the entropic method's reports in an answer (left out of the other methods' answers)
SINKHORN_FIELD = Field(
    None, description="method entropic: how its Sinkhorn solve ended", exclude_if=lambda v: v is None
)
EPSILON_CHOICE_FIELD = Field(
    None,
    description="method entropic with epsilon auto: the ε chosen, the rule and its scores",
    exclude_if=lambda v: v is None,
)


Map = Annotated[AffineMap | DiscreteMap | GridMap | EntropicMap, Field(discriminator="kind")]


class PathEntry(BaseModel):
    """The displacement interpolant at synthetic time ``s``; ``mean`` and ``cov`` for Gaussians."""

    s: float
    distance_from_source: float
    distance_to_target: float
    mean: OutVector | None = None
    cov: OutMatrix | None = None
    density: GridArray | None = Field(
        None, description="grid maps: the displacement interpolant ρ(s) at the cell centres (unit mass)"
    )

    @classmethod
    def of(cls, p) -> PathEntry:
        if isinstance(p, PathPoint):
            return cls(
                s=p.s,
                distance_from_source=p.distance_from_source,
                distance_to_target=p.distance_to_target,
                mean=_l(p.gaussian.mean),
                cov=_l(p.gaussian.cov),
            )
        density = getattr(p, "density", None)
        return cls(
            s=p.s,
            distance_from_source=p.distance_from_source,
            distance_to_target=p.distance_to_target,
            density=None if density is None else np.asarray(density, float),
        )


def _map_of(m, grid: Grid | None = None) -> AffineMap | DiscreteMap | GridMap | EntropicMap:
    from ocp.transport.entropic import EntropicMap as OcpEntropicMap

    if isinstance(m, OcpEntropicMap):
        return EntropicMap.of(m)
    if isinstance(m, GaussianMap):
        return AffineMap.of(m.matrix, m.offset)
    if isinstance(m, OcpDiscreteMap):
        return DiscreteMap.of(m)
    assert grid is not None
    return GridMap.of(m, grid)


class SolverReport(BaseModel):
    name: str
    status: str
    outcome: Outcome | None = Field(
        None, description="how the solve ended, in the one vocabulary every solver shares (`status`: its own words)"
    )
    iterations: int
    seconds: float = Field(description="solve time, after any build")
    build_seconds: float | None = Field(None, description="time to build the symbolic problem (0 when cached)")
    cached: bool | None = Field(None, description="the built problem came from this worker's cache")
    passes: int | None = Field(None, description="NLP solves (a bounded terminal may first try exact)")
    duality_gap: float | None = Field(
        None, description="(cost − dual bound)/cost of the covariance part; ≈ 0 certifies a global optimum"
    )
    certified: bool | None = None
    mean: SolverReport | None = Field(None, description="the mean part's QP solver")


def check_chained(horizons) -> None:
    """A model's horizons (each with ``start`` and ``end``): each ends after it starts, where the
    next one starts; a ValueError names the first that does not."""
    for j, h in enumerate(horizons):
        if not h.end > h.start:
            raise ValueError(f"horizons[{j}]: end must exceed start")
        if j and h.start != horizons[j - 1].end:
            raise ValueError(
                f"horizons[{j}] starts at {h.start}, not where horizons[{j - 1}] ends ({horizons[j - 1].end})"
            )
