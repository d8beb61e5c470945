"""Transport: the requests and responses of ``/v1/wasserstein``, ``/v1/brenier-map`` and
``/v1/transport/geodesic``, validated as a whole and converted into the ``ocp`` objects the solvers
take.
"""

from __future__ import annotations

import math
from enum import StrEnum
from typing import TYPE_CHECKING, Annotated

import numpy as np
from pydantic import (
    BaseModel,
    Field,
    model_validator,
)

from models import limits
from models.arrays import (
    FieldError,
    FiniteFloat,
    GridValues,
    as_array,
)
from models.base import (
    DEBIAS_DESCRIPTION,
    DEFAULT_STEPS,
    EPSILON_CHOICE_FIELD,
    EPSILON_DESCRIPTION,
    SINKHORN_FIELD,
    EntropicMap,
    Epsilon,
    EpsilonChoiceReport,
    EvaluatePoints,
    GridArray,
    GridMap,
    Map,
    OutMatrix,
    PathEntry,
    RasterMethod,
    SinkhornReport,
    Steps,
    _GridPair,
    _l,
    _map_of,
    _Request,
    _same_dim,
)
from models.densities import _ARRAY_LEAVES, Density, Grid, _check_nested
from ocp.core.report import Outcome
from ocp.transport.discrete import Empirical
from ocp.transport.distances import BrenierResult, DistanceResult
from ocp.transport.gaussian import GaussianMap


class WassersteinRequest(_Request):
    source: Density
    target: Density

    @model_validator(mode="after")
    def _dims(self):
        _same_dim(self.source, self.target, "source", "target")
        return self


class BrenierMethod(StrEnum):
    """How the Brenier map is computed when not by default (the closed form for two Gaussians,
    the exact LP's barycentric projection for samples); the densities are put on ``grid`` as for
    geodesics and the map is a ``GridMap``, defined everywhere (the paper's Table I):
    ``lp`` the exact LP between the cell masses (without a grid, between the samples as by
    default), ``static`` the back-and-forth method, ``monge_ampere`` Newton on the Monge–Ampère
    equation (1-D and 2-D grids, cells of any sides; densities floored at 1e-4 of their maximum)."""

    lp = "lp"
    static = "static"
    monge_ampere = "monge_ampere"
    entropic = "entropic"


class _MapRequest(_GridPair):
    """A Brenier map between the pair, by ``method`` (see :class:`BrenierMethod`)."""

    if TYPE_CHECKING:
        method: BrenierMethod | None
        grid: Grid | None
        epsilon: float | str
        debias: bool

    @model_validator(mode="wrap")
    @classmethod
    def _entropic_sample_limit(cls, data, handler):
        """The entropic map takes more points than the exact LP: its densities are bounded by
        ``max_entropic_samples``, every other method's by ``max_samples``."""
        if isinstance(data, dict) and data.get("method") == BrenierMethod.entropic.value:
            with limits.samples_limited_by("max_entropic_samples"):
                return handler(data)
        return handler(data)

    def is_entropic(self) -> bool:
        return self.method is BrenierMethod.entropic

    def entropic_pair(self) -> tuple[Empirical, Empirical]:
        """The two samples densities of method entropic as weighted points (ocp's ``Empirical``)."""
        a, b = self._densities()
        assert a.kind == b.kind == "samples"
        return a.to_ocp(), b.to_ocp()

    def resolved_epsilon(self) -> float | None:
        """ε of an entropic map, None for ``"auto"``."""
        return None if self.epsilon == "auto" else float(self.epsilon)

    def on_grid(self) -> bool:
        """Whether the map is computed on a grid (a ``GridMap``)."""
        if self.method in (BrenierMethod.static, BrenierMethod.monge_ampere):
            return True
        return self.method is BrenierMethod.lp and self.has_grid()

    def _check_method(self) -> None:
        a, b = self._densities()
        _same_dim(a, b, *self._pair)
        if self.epsilon != "auto" and not self.is_entropic():  # (a stored job request repeats the default)
            raise FieldError(("epsilon",), "epsilon is the regularisation of method entropic; give method entropic")
        if self.debias and not self.is_entropic():
            raise FieldError(("debias",), "debias is an option of method entropic; give method entropic")
        if self.is_entropic():
            for name, d in zip(self._pair, (a, b), strict=True):
                if d.kind != "samples":
                    raise FieldError(
                        (name,),
                        f"method entropic maps samples onto samples; {name} is a {d.kind} density "
                        "(for grids use static, lp or monge_ampere; for two Gaussians leave out method)",
                    )
            if self.grid is not None:
                raise FieldError(("grid",), "method entropic works on the samples themselves: leave out grid")
            return
        if not self.on_grid():
            if self.grid is not None:
                raise FieldError(("grid",), "grid is used by the grid methods only (lp, static, monge_ampere)")
            return
        grid = self._check_grid()
        cells = math.prod(grid.shape)
        steps = len(getattr(self, "steps", ()))
        limits.check("max_response_values", cells * (steps + 2 * grid.dim + 1), "numbers in the map and its path")
        if self.method is BrenierMethod.monge_ampere:
            _check_monge_ampere(grid)
        if self.method is BrenierMethod.lp:
            for name, d in zip(self._pair, (a, b), strict=True):
                limits.check("max_samples", _positive_cells_bound(d, grid), f"number of {name}'s cells with mass (lp)")


def _check_monge_ampere(grid: Grid) -> None:
    if grid.dim > 2:
        raise FieldError(
            ("method",), f"method monge_ampere is implemented on 1-D and 2-D grids, not {grid.dim}-D (use static or lp)"
        )
    if min(grid.shape) < 4:
        raise FieldError(("grid", "shape"), "method monge_ampere needs at least 4 cells along each axis")
    limits.check("max_monge_ampere_cells", math.prod(grid.shape), "number of grid cells for method monge_ampere")


def _positive_cells_bound(density, grid: Grid) -> int:
    """At most how many cells of ``grid`` the density puts mass in (cheap: no gridding)."""
    if density.kind == "grid" and density.grid == grid:
        return int(np.count_nonzero(as_array(density.values)))
    if density.kind == "samples":
        return min(math.prod(grid.shape), len(density.points))
    return math.prod(grid.shape)


class BrenierMapRequest(_MapRequest):
    source: Density
    target: Density
    steps: Steps = Field(default_factory=lambda: list(DEFAULT_STEPS))
    method: BrenierMethod | None = Field(None, description="unset: closed form (Gaussians) or exact LP (samples)")
    grid: Grid | None = Field(
        None, description="grid methods: the grid (required unless both are grid densities on one grid)"
    )
    evaluate: EvaluatePoints | None = None
    rasterise: RasterMethod = Field(RasterMethod.auto, description="grid methods: how samples are put on the grid")
    bandwidth: Annotated[FiniteFloat, Field(gt=0)] | None = Field(
        None, description="kernel: factor on the data covariance (Scott's rule by default)"
    )
    tolerance: Annotated[FiniteFloat, Field(gt=0, le=0.1)] | None = Field(
        None,
        description="static, monge_ampere: the stopping tolerance (each method's default when unset); "
        "entropic: the ℓ¹ marginal error of the plan (default 1e-4)",
    )
    max_iterations: Annotated[int, Field(strict=True, ge=1, le=100000)] | None = Field(
        None, description="static, monge_ampere: the iteration bound; entropic: Sinkhorn's (default 10 000)"
    )
    epsilon: Epsilon = Field("auto", description=EPSILON_DESCRIPTION)
    debias: bool = Field(False, description=DEBIAS_DESCRIPTION)

    @model_validator(mode="after")
    def _consistent(self):
        self._check_method()
        if self.evaluate is not None:
            everywhere = self.on_grid() or self.is_entropic() or self.source.kind == self.target.kind == "gaussian"
            if not everywhere:
                raise FieldError(
                    ("evaluate",),
                    "evaluate needs a map defined everywhere: the affine map of two Gaussians, a grid method "
                    "(lp, static, monge_ampere) on a grid, or the entropic map of samples (method entropic); the "
                    "exact LP's map is defined at the source samples only",
                )
            bad = [i for i, p in enumerate(self.evaluate) if len(p) != self.source.dim]
            if bad:
                raise FieldError(
                    ("evaluate", bad[0]),
                    f"evaluate[{bad[0]}] has {len(self.evaluate[bad[0]])} coordinates, the densities {self.source.dim}",
                )
        return self


class GeodesicMethod(StrEnum):
    """``proximal``: Douglas–Rachford splitting of the Benamou–Brenier problem (Papadakis, Peyré
    & Oudet), coarse to fine — any grid; ``ipopt``: the same discretisation solved exactly by
    IPOPT — small grids and 1-D, the accurate reference; ``static``: the Brenier map by the
    back-and-forth method (Jacobs & Léger) and its displacement interpolation — W₂ geodesics on
    any grid in a fraction of the time (``time_steps`` does not apply)."""

    proximal = "proximal"
    ipopt = "ipopt"
    static = "static"


def _check_space_time(method: GeodesicMethod, cells: int, time_steps: int) -> None:
    """The dynamic methods' size limit on grid cells × time steps (the static method has no
    time grid: its size is the grid's, limited by ``max_grid_cells``)."""
    from models import limits

    if method is GeodesicMethod.ipopt:
        limits.check("max_ipopt_space_time_cells", cells * time_steps, "grid cells × time steps")
    elif method is GeodesicMethod.proximal:
        limits.check("max_space_time_cells", cells * time_steps, "grid cells × time steps")


class Unbalanced(_Request):
    """Wasserstein–Fisher–Rao transport: mass may grow or shrink at a cost set by δ."""

    length_scale: Annotated[FiniteFloat, Field(gt=0)] = Field(
        description="δ > 0 in the grid's length unit: the action is ∫∫ (|m|² + δ² ζ²)/ρ with ∂ₛρ + ∇·m = ζ "
        "(the growth rate α = ζ/ρ costs δ² α² ρ); large δ makes growth dear (δ → ∞: W₂), small δ cheap"
    )


def _boolean(value, path: str) -> None:
    if not isinstance(value, bool):
        raise ValueError(f"{path} must be true or false, got {type(value).__name__}")


def _finite(value, path: str) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{path} must be a finite number, got {value!r}")


_ARRAY_LEAVES[_boolean] = (lambda a: (a == 0) | (a == 1), "0 or 1")
_ARRAY_LEAVES[_finite] = (np.isfinite, "finite")

DYNAMIC_ONLY = ("obstacle", "potential", "unbalanced")
#: the smallest δ of unbalanced transport, in cells of the grid
MIN_LENGTH_SCALE = 1e-6


class _DynamicOptions(_Request):
    """The fields only the dynamic (Benamou–Brenier) methods honour."""

    obstacle: GridValues | None = Field(
        None,
        description="booleans nested following grid.shape: true where no mass may be at any time "
        "(a density's mass there up to 1e-6 of it, a rasterised tail, is removed; more is refused); "
        "or an encoded array of 0 and 1",
    )
    potential: GridValues | None = Field(
        None, description="V at the cell centres, nested following grid.shape: the running cost ∫∫ V ρ dx ds"
    )
    unbalanced: Unbalanced | None = Field(
        None,
        description="WFR transport: the densities keep their masses (a grid density's Σ values × cell volume, "
        "samples' count or Σ weights, a Gaussian's 1), frames carry theirs, squared_distance is WFR²",
    )

    def _check_dynamic(self, grid: Grid, method: GeodesicMethod) -> None:
        given = [name for name in DYNAMIC_ONLY if getattr(self, name) is not None]
        if given and method is GeodesicMethod.static:
            raise FieldError(
                (given[0],),
                f"method static cannot honour {given[0]} (a static map moves mass in straight lines and keeps it); "
                "the dynamic methods proximal and ipopt can",
            )
        shape = list(grid.shape)
        if self.unbalanced is not None:
            cell = min((hi - lo) / n for lo, hi, n in zip(grid.lower, grid.upper, grid.shape, strict=True))
            if self.unbalanced.length_scale < MIN_LENGTH_SCALE * cell:
                # below it growth costs nothing the solver can represent (δ = 5e-324, found by
                # schemathesis, divided by zero); the distance is then 0 whatever the densities
                raise FieldError(
                    ("unbalanced", "length_scale"),
                    f"length_scale {self.unbalanced.length_scale:g} is below {MIN_LENGTH_SCALE:g} of the grid's "
                    f"smallest cell ({cell:g}): growth would cost nothing; use a larger δ",
                )
        if self.obstacle is not None:
            try:
                _check_nested(self.obstacle, shape, "obstacle", _boolean)
            except ValueError as exc:
                raise FieldError(("obstacle",), str(exc)) from None
        if self.potential is not None:
            try:
                _check_nested(self.potential, shape, "potential", _finite)
            except ValueError as exc:
                raise FieldError(("potential",), str(exc)) from None

    def dynamic_options(self) -> dict:
        """The :class:`~ocp.geodesic.BenamouBrenierProblem` keywords of these fields."""
        return {
            "obstacle": None if self.obstacle is None else np.asarray(self.obstacle, dtype=bool),
            "potential": None if self.potential is None else np.asarray(self.potential, dtype=float),
            "length_scale": None if self.unbalanced is None else self.unbalanced.length_scale,
        }


class GeodesicRequest(_GridPair, _DynamicOptions):
    """Two densities and the grid of the geodesic. Densities that are not grid densities are
    put on ``grid``: a Gaussian by its PDF at the cell centres (truncated to the box), samples
    with ``density`` values by linear interpolation of those values, samples with weights (or
    none) by binning each point's mass into its cell."""

    source: Density
    target: Density
    grid: Grid | None = Field(None, description="required unless both densities are grid densities on one grid")
    time_steps: Annotated[int, Field(strict=True, ge=2, le=4096)] = Field(
        32,
        description="T ≥ 2, the number of steps of the synthetic time s ∈ [0, 1] (T = 1 has no intermediate density)",
    )
    method: GeodesicMethod = GeodesicMethod.proximal
    tolerance: Annotated[FiniteFloat, Field(gt=0, le=0.1)] | None = Field(
        None,
        description="proximal: on the relative residual and W₂² change (default 3e-4); ipopt: KKT (default 1e-7); "
        "static: on the relative gain of the dual W₂² over 5 iterations (default 1e-4)",
    )
    max_iterations: Annotated[int, Field(strict=True, ge=1, le=100000)] | None = Field(
        None,
        description="proximal and static: per level of the coarse-to-fine solve (defaults 5000 and 300); "
        "ipopt: IPOPT's (default 1000)",
    )
    frames: Steps = Field(default_factory=lambda: list(DEFAULT_STEPS), description="the s to return")

    @model_validator(mode="after")
    def _consistent(self):
        from models import limits

        grid = self._check_grid()
        cells = math.prod(grid.shape)
        _check_space_time(self.method, cells, self.time_steps)
        limits.check("max_response_values", len(self.frames) * cells * (1 + grid.dim), "numbers in the frames")
        self._check_dynamic(grid, self.method)
        return self

    def to_ocp(self):
        """The :class:`ocp.geodesic.BenamouBrenierProblem` (rasterising as documented; unbalanced,
        each density scaled to its mass)."""
        from ocp.geodesic import BenamouBrenierProblem

        grid, source, target = self.grid_values()
        if self.unbalanced is not None:
            source, target = source * self.source.mass(), target * self.target.mass()
        return BenamouBrenierProblem(grid, source, target, self.time_steps, **self.dynamic_options())


class WassersteinMethod(StrEnum):
    """How the distance was computed."""

    gaussian_closed_form = "gaussian_closed_form"
    exact_lp = "exact_lp"
    quantile_1d = "quantile_1d"
    grid = "grid"
    static = "static"


class MapMethod(StrEnum):
    """How a Brenier map was computed: as for distances, or by a grid method of Table I."""

    gaussian_closed_form = "gaussian_closed_form"
    exact_lp = "exact_lp"
    quantile_1d = "quantile_1d"
    grid = "grid"
    lp = "lp"
    static = "static"
    monge_ampere = "monge_ampere"
    entropic = "entropic"


class WassersteinResponse(BaseModel):
    distance: float = Field(description="W₂")
    squared_distance: float = Field(description="W₂²")
    method: WassersteinMethod

    @classmethod
    def of(cls, r: DistanceResult) -> WassersteinResponse:
        return cls(distance=r.distance, squared_distance=r.squared_distance, method=r.method)


class BrenierMapResponse(BaseModel):
    map: Map
    distance: float = Field(description="W₂ between source and target")
    squared_distance: float
    method: MapMethod
    path: list[PathEntry]
    evaluated: OutMatrix | None = Field(None, description="the map at the request's `evaluate` points, n × d")
    convergence: GeodesicConvergence | None = Field(None, description="grid methods: the solver's convergence")
    sinkhorn: SinkhornReport | None = SINKHORN_FIELD
    epsilon_choice: EpsilonChoiceReport | None = EPSILON_CHOICE_FIELD

    @classmethod
    def of_entropic(cls, r, steps: list[float], seconds: float, evaluate=None) -> BrenierMapResponse:
        """From an :class:`ocp.transport.entropic.EntropicResult`: W₂² is the map's cost
        Σ_i a_i |T_ε(x_i) − x_i|², the path W(s) = s·W."""
        w = float(np.sqrt(max(r.squared_distance, 0.0)))
        return cls(
            map=EntropicMap.of(r.map),
            distance=w,
            squared_distance=r.squared_distance,
            method=MapMethod.entropic,
            path=[PathEntry(s=s, distance_from_source=s * w, distance_to_target=(1 - s) * w) for s in steps],
            evaluated=None if evaluate is None else _l(r.map.evaluate(np.asarray(evaluate, float))),
            sinkhorn=SinkhornReport.of(r, seconds),
            epsilon_choice=None if r.choice is None else EpsilonChoiceReport.of(r.choice),
        )

    @classmethod
    def of(cls, r: BrenierResult, evaluate=None) -> BrenierMapResponse:
        evaluated = None
        if evaluate is not None:  # the request allows it for the affine map only
            assert isinstance(r.map, GaussianMap)
            x = np.asarray(evaluate, float)
            evaluated = _l(x @ r.map.matrix.T + r.map.offset)
        return cls(
            map=_map_of(r.map),
            distance=r.distance,
            squared_distance=r.distance**2,
            method=r.method,
            path=[PathEntry.of(p) for p in r.path],
            evaluated=evaluated,
        )

    @classmethod
    def of_grid(cls, m, grid: Grid, steps: list[float], evaluate=None) -> BrenierMapResponse:
        """From an :class:`ocp.maps.GridMap`; the path gives W₂(ρ₀, ρ(s)) = s W₂ and the frames."""
        w = float(np.sqrt(max(m.squared_distance, 0.0)))
        return cls(
            map=GridMap.of(m, grid),
            distance=w,
            squared_distance=m.squared_distance,
            method=MapMethod(m.method),
            path=[
                PathEntry(s=s, distance_from_source=s * w, distance_to_target=(1 - s) * w, density=m.frame(s).density)
                for s in steps
            ],
            evaluated=None if evaluate is None else _l(m.evaluate(np.asarray(evaluate, float))),
            convergence=GeodesicResponse.convergence_of(m),
        )


class GeodesicConvergence(BaseModel):
    converged: bool
    status: str = Field(description="the solver's status (converged, max_iterations, time_limit, IPOPT's status)")
    outcome: Outcome | None = Field(
        None, description="how the solve ended, in the one vocabulary every solver shares (`status`: its own words)"
    )
    iterations: int
    residual: float = Field(
        description="proximal: relative distance between the iterate satisfying continuity and the one "
        "consistent with the centred variables; ipopt: relative continuity residual; static: the push-forward's "
        "mismatch ½∫|T#ρ₀ − ρ₁| (mass units)"
    )
    energy_change: float | None = Field(
        None,
        description="relative change of W₂² over the solver's last check "
        "(static, and monge_ampere after its monotone scheme: relative gap between the map's cost "
        "∫|T − x|² dρ₀ and the dual W₂²; large where the map has a kink)",
    )
    negative_mass: float = Field(description="largest mass below 0 in any time face before the frames were clipped")
    seconds: float = Field(description="solve time, including any build")
    build_seconds: float = Field(
        0.0, description="ipopt: time to build the symbolic problem (0 when cached in the worker)"
    )


BrenierMapResponse.model_rebuild()  # their convergence fields refer to GeodesicConvergence


class GeodesicFrame(BaseModel):
    s: float
    density: GridArray = Field(
        description="ρ(·, s) at the cell centres, nested following grid.shape, unit mass (unbalanced: `mass`)"
    )
    velocity: GridArray = Field(
        description="v(·, s): d arrays nested following grid.shape; 0 where ρ is below the floor"
    )
    mass: float = Field(description="∫ ρ(·, s): 1, or with `unbalanced` the mass the geodesic has at s")


def _potential_energy(r) -> float | None:
    return r.potential_energy if getattr(r.problem, "potential", None) is not None else None


POTENTIAL_ENERGY = Field(
    None,
    description="with a `potential`: ∫∫ V ρ dx ds along the geodesic (its cost is squared_distance plus this)",
    exclude_if=lambda v: v is None,
)


class GeodesicResponse(BaseModel):
    squared_distance: float = Field(
        description="W₂² of the discrete Benamou–Brenier problem (with `unbalanced`: WFR², the action of the path)"
    )
    distance: float = Field(description="W₂")
    method: str
    grid: Grid = Field(description="the grid of the frames")
    time_steps: int | None = Field(description="the synthetic time steps of a dynamic method (null for static)")
    density_floor: float = Field(
        description="velocity is 0 where ρ < density_floor · max ρ(·, s) (static: 0, "
        "the velocity is the mean displacement of whatever mass reaches a cell)"
    )
    frames: list[GeodesicFrame]
    convergence: GeodesicConvergence
    potential_energy: float | None = POTENTIAL_ENERGY

    @classmethod
    def of(cls, r, grid, frames: list[float]) -> GeodesicResponse:
        from ocp.geodesic import DENSITY_FLOOR

        out = []
        cell = grid.to_ocp().cell_volume
        for s in frames:
            f = r.frame(s)
            out.append(
                GeodesicFrame(
                    s=f.s,
                    density=np.asarray(f.density, float),
                    velocity=np.asarray(f.velocity, float),
                    mass=float(np.sum(f.density) * cell),
                )
            )
        return cls(
            squared_distance=r.squared_distance,
            distance=float(np.sqrt(max(r.squared_distance, 0.0))),
            method=r.method,
            grid=grid,
            time_steps=getattr(r.problem, "time_steps", None),
            density_floor=getattr(r, "density_floor", DENSITY_FLOOR),
            frames=out,
            convergence=cls.convergence_of(r),
            potential_energy=_potential_energy(r),
        )

    @staticmethod
    def convergence_of(r) -> GeodesicConvergence:
        change = r.energy_change if np.isfinite(r.energy_change) else None
        return GeodesicConvergence(
            converged=r.converged,
            status=r.status,
            outcome=r.report.outcome,
            iterations=r.iterations,
            residual=r.residual,
            energy_change=change,
            negative_mass=r.negative_mass,
            seconds=r.seconds,
            build_seconds=r.build_seconds,
        )
