"""Data-driven modelling (Problem 1.2): the requests and responses of ``/v1/models/propagate``,
``/v1/models/identify`` and ``/v1/models/simulate``.
"""

from __future__ import annotations

import math
from itertools import pairwise
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Discriminator,
    Field,
    PrivateAttr,
    Tag,
    model_validator,
)

from models import limits
from models.arrays import (
    FieldError,
    FiniteFloat,
    Vector,
    _cap_length,
    as_array,
    decode_array,
    encodable,
    symmetric_array,
)
from models.base import (
    Epsilon,
    GridArray,
    OutMatrix,
    OutVector,
    RasterMethod,
    _grid_axes,
    _l,
    _Request,
    check_chained,
)
from models.densities import Density, GaussianDensity, Grid, SamplesDensity
from models.snapshots import Coupling, SampleModel
from models.systems import ContinuousSystemModel
from models.transport import (
    POTENTIAL_ENERGY,
    GeodesicConvergence,
    GeodesicMethod,
    GeodesicResponse,
    _check_space_time,
    _DynamicOptions,
    _potential_energy,
)


class UniformBox(_Request):
    """The uniform density on the box [lower, upper] (sampled for propagation)."""

    kind: Literal["uniform"]
    lower: Vector
    upper: Vector

    @model_validator(mode="after")
    def _box(self):
        if len(self.lower) != len(self.upper):
            raise ValueError("lower and upper must have the same length")
        if not all(hi > lo for lo, hi in zip(self.lower, self.upper, strict=True)):
            raise ValueError("upper must exceed lower on every axis")
        volume = math.prod(hi - lo for lo, hi in zip(self.lower, self.upper, strict=True))
        if not (math.isfinite(volume) and volume > 0):
            raise ValueError("the box's volume is not a positive finite number; rescale it")
        return self

    @property
    def dim(self) -> int:
        return len(self.lower)


InitialDensity = Annotated[GaussianDensity | SamplesDensity | UniformBox, Field(discriminator="kind")]


class PropagateRequest(_Request):
    """Samples of ``initial`` — given (``samples`` with PDF values in ``density``) or drawn
    (``count`` draws of a Gaussian or a uniform box with ``seed``) — propagated through
    ``system`` with their exact PDF values (Liouville, method of characteristics)."""

    system: ContinuousSystemModel
    initial: InitialDensity
    count: Annotated[int, Field(strict=True, ge=1)] | None = Field(
        None, description="draws of a gaussian or uniform initial density"
    )
    seed: Annotated[int, Field(strict=True, ge=0)] = 0
    t0: FiniteFloat = 0.0
    times: Annotated[list[FiniteFloat], Field(min_length=1), _cap_length("max_path_steps", "number of times")]

    @model_validator(mode="after")
    def _consistent(self):
        if self.initial.dim != self.system.dim:
            raise ValueError(f"initial is {self.initial.dim}-dimensional but the system has {self.system.dim} states")
        if self.initial.kind == "samples":
            if self.initial.density is None:
                raise ValueError("initial: samples need PDF values (density) to be propagated with their PDF")
            if self.count is not None:
                raise ValueError("count is for drawn (gaussian or uniform) initial densities, not given samples")
            n = len(self.initial.points)
        else:
            if self.count is None:
                raise ValueError(f"count is required to draw samples of a {self.initial.kind} initial density")
            limits.check("max_samples", self.count, "number of samples")
            n = self.count
        if any(t < self.t0 for t in self.times):
            raise ValueError(f"times must not precede t0 = {self.t0}")
        limits.check("max_response_values", n * len(self.times) * (3 * self.system.dim + 1), "numbers in the response")
        return self

    def initial_samples(self) -> tuple[np.ndarray, np.ndarray]:
        """(points (N, n), log PDF values (N,)); −inf where the PDF is 0."""
        return initial_samples(self.initial, self.count, self.seed)


def initial_samples(init, count: int | None, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The given samples with their log PDF values, or ``count`` draws (with ``seed``) of a
    Gaussian or uniform box with theirs; −inf where the PDF is 0."""
    if init.kind == "samples":
        with np.errstate(divide="ignore"):
            density = as_array(init.density) if init.density is not None else np.full(len(init.points), np.nan)
            return as_array(init.points), np.log(density)
    r = np.random.default_rng(seed)
    if count is None:  # the request's validator requires a count for these
        raise ValueError("count is required to draw points of a gaussian or uniform initial density")
    if init.kind == "uniform":
        lo, hi = as_array(init.lower), as_array(init.upper)
        return lo + (hi - lo) * r.random((count, len(lo))), np.full(count, -np.sum(np.log(hi - lo)))
    from ocp.errors import DomainError

    mean, cov = as_array(init.mean), symmetric_array(init.cov)
    w, V = np.linalg.eigh(cov)
    if w.min() <= 1e-12 * max(w.max(), 1e-300):
        raise DomainError("a Gaussian with a singular covariance has no PDF to propagate", ("initial", "cov"))
    z = r.standard_normal((count, len(mean)))
    x = mean + (z * np.sqrt(w)) @ V.T
    logpdf = -0.5 * np.sum(z**2, axis=1) - 0.5 * (len(mean) * np.log(2 * np.pi) + np.sum(np.log(w)))
    return x, logpdf


class Observation(_Request):
    time: FiniteFloat
    density: Density


SAMPLES_SPACE = (
    "without a grid every observation must be samples (identify then works on the points, in any dimension); "
    "give a grid to put gaussian or grid observations on it"
)


#: the fields identify honours only on a grid, with their defaults (a stored request repeats them)
_GRID_ONLY = {
    "method": GeodesicMethod.proximal,
    "time_steps": 32,
    "tolerance": None,
    "max_iterations": None,
    "rasterise": RasterMethod.auto,
    "bandwidth": None,
    "obstacle": None,
    "potential": None,
    "unbalanced": None,
}


class IdentifyRequest(_DynamicOptions):
    """Observations η_j at strictly increasing times t_j (any spacing) → per horizon the
    Benamou–Brenier geodesic between η_j and η_{j+1} on ``grid``, in physical time; or, without a
    grid and with every observation samples, the transport map between consecutive snapshots
    (``coupling``) and its displacement interpolation, in any dimension."""

    observations: Annotated[
        list[Observation], Field(min_length=2), _cap_length("max_horizons", "number of observations")
    ]
    grid: Grid | None = Field(
        None,
        description="the grid the densities are put on; without one, every observation must be samples and "
        "identify works on the points (`coupling`)",
    )
    time_steps: Annotated[int, Field(strict=True, ge=2, le=4096)] = 32
    method: GeodesicMethod = GeodesicMethod.proximal
    tolerance: Annotated[FiniteFloat, Field(gt=0, le=0.1)] | None = None
    max_iterations: Annotated[int, Field(strict=True, ge=1, le=100000)] | None = None
    frames_per_horizon: Annotated[int, Field(strict=True, ge=2, le=1000)] = Field(
        5, description="frames at t_j + s Δt_j for s = 0, 1/(F−1), …, 1"
    )
    rasterise: RasterMethod = RasterMethod.auto
    bandwidth: Annotated[FiniteFloat, Field(gt=0)] | None = Field(
        None, description="kernel: factor on the data covariance (Scott's rule by default)"
    )
    coupling: Coupling = Field(
        Coupling.auto,
        description="on samples (no grid): `lp` the exact LP, `entropic` the entropic map, `auto` the LP up to "
        "2000 points a snapshot and the entropic map above",
    )
    epsilon: Epsilon = Field(
        "auto",
        description='coupling entropic: the regularisation ε > 0 in the units of ½|x − y|², or "auto" (the '
        "default): chosen per horizon by hold-out (each horizon's epsilon_choice says which and why)",
    )

    @model_validator(mode="wrap")
    @classmethod
    def _sample_space_limit(cls, data, handler):
        """On samples the snapshots are bounded by ``max_entropic_samples`` (coupling lp checks
        ``max_samples`` itself); on a grid by ``max_samples``, as densities put on a grid are."""
        if isinstance(data, dict) and data.get("grid") is None and data.get("coupling") != Coupling.lp.value:
            with limits.samples_limited_by("max_entropic_samples"):
                return handler(data)
        return handler(data)

    @model_validator(mode="after")
    def _consistent(self):
        times = [o.time for o in self.observations]
        bad = [j for j in range(1, len(times)) if not times[j] > times[j - 1]]
        if bad:
            raise ValueError(f"observation times must increase strictly; observations[{bad[0]}] does not")
        if self.grid is None:
            return self._check_samples()
        if self.coupling is not Coupling.auto or self.epsilon != "auto":
            name = "coupling" if self.coupling is not Coupling.auto else "epsilon"
            raise FieldError((name,), f"{name} is for identify on samples (no grid); on a grid give method instead")
        _grid_axes(self.grid, "grid")
        for j, o in enumerate(self.observations):
            if o.density.dim != self.grid.dim:
                raise ValueError(
                    f"observations[{j}] is {o.density.dim}-dimensional, the grid {self.grid.dim}-dimensional"
                )
        cells = math.prod(self.grid.shape)
        _check_space_time(self.method, cells, self.time_steps)
        limits.check(
            "max_response_values",
            (len(times) - 1) * self.frames_per_horizon * cells * (1 + self.grid.dim),
            "numbers in the frames",
        )
        self._check_dynamic(self.grid, self.method)
        return self

    def _check_samples(self):
        for j, o in enumerate(self.observations):
            if o.density.kind != "samples":
                raise FieldError(
                    ("observations", j, "density"), f"observations[{j}] is {o.density.kind}: {SAMPLES_SPACE}"
                )
        given = [name for name, default in _GRID_ONLY.items() if getattr(self, name) != default]
        if given:
            raise FieldError(
                (given[0],), f"{given[0]} is for identify on a grid; on samples give coupling (and epsilon)"
            )
        d = self.observations[0].density.dim
        for j, o in enumerate(self.observations):
            if o.density.dim != d:
                raise FieldError(
                    ("observations", j, "density"),
                    f"observations[{j}] is {o.density.dim}-dimensional, observations[0] {d}-dimensional",
                )
        # (the snapshots' sizes are bounded as they are parsed: see _sample_space_limit)
        sizes = [len(o.density.points) for o in self.observations if isinstance(o.density, SamplesDensity)]
        if self.epsilon != "auto" and self.coupling is Coupling.lp:
            raise FieldError(("epsilon",), "epsilon is the regularisation of coupling entropic; give coupling entropic")
        # frames: the source's points (entropic) or the LP plan's support (at most n + m − 1 points)
        frames = sum(
            self.frames_per_horizon * (a + (b - 1 if self.coupling is Coupling.lp else 0)) * (d + 1) + b * (d + 2)
            for a, b in pairwise(sizes)
        )
        limits.check("max_response_values", frames, "numbers in the frames and maps")
        return self

    @property
    def on_samples(self) -> bool:
        """Whether identify works on the samples (no grid)."""
        return self.grid is None

    #: index in the original request of ``observations[0]`` (``horizon`` parts keep two)
    _first: int = PrivateAttr(0)

    @property
    def horizons(self) -> int:
        return len(self.observations) - 1

    def horizon(self, j: int) -> IdentifyRequest:
        """This request cut to horizon j alone (observations j and j + 1): what one parallel part
        needs, already validated; errors still name the observations by their original index."""
        part = self.model_copy(update={"observations": self.observations[j : j + 2]})
        part._first = self._first + j
        return part

    def horizon_snapshots(self, j: int):
        """The two snapshots of horizon j as weighted points (ocp's ``Empirical``)."""
        a, b = (self.observations[k].density for k in (j, j + 1))
        assert isinstance(a, SamplesDensity) and isinstance(b, SamplesDensity)  # checked by _check_samples
        return a.to_ocp(), b.to_ocp()

    def resolved_epsilon(self) -> float | None:
        """ε of an entropic coupling, None for ``"auto"``."""
        return None if self.epsilon == "auto" else float(self.epsilon)

    def horizon_problem(self, j: int):
        """The geodesic problem of horizon j (η_j → η_{j+1}) on the grid."""
        from ocp.errors import DomainError
        from ocp.geodesic import BenamouBrenierProblem

        assert self.grid is not None  # on samples there is no geodesic problem
        grid = self.grid.to_ocp()
        values = []
        for k in (j, j + 1):
            density = self.observations[k].density
            try:
                gridded = density.on_grid(grid, self.rasterise.value, self.bandwidth).values
            except DomainError as exc:
                k0 = self._first + k
                raise type(exc)(
                    f"observations[{k0}]: {exc.detail}", ("observations", k0, "density", *exc.loc)
                ) from None
            values.append(gridded * density.mass() if self.unbalanced is not None else gridded)
        return BenamouBrenierProblem(grid, values[0], values[1], self.time_steps, **self.dynamic_options())


class ModelFrame(BaseModel):
    model_config = ConfigDict(extra="ignore")
    time: FiniteFloat
    velocity: Annotated[list, BeforeValidator(decode_array)] = Field(
        description="d arrays nested following grid.shape (or encoded, as `?arrays=base64` gives them)"
    )


class ModelHorizon(BaseModel):
    model_config = ConfigDict(extra="ignore")
    start: FiniteFloat
    end: FiniteFloat
    frames: Annotated[list[ModelFrame], Field(min_length=2)]


class IdentifiedModel(BaseModel):
    """An identify result (its grid and horizons; other fields are ignored)."""

    model_config = ConfigDict(extra="ignore")
    grid: Grid
    horizons: Annotated[list[ModelHorizon], Field(min_length=1)]

    @model_validator(mode="after")
    def _consistent(self):
        _grid_axes(self.grid, "model.grid")
        shape = (self.grid.dim, *self.grid.shape)
        check_chained(self.horizons)
        for j, h in enumerate(self.horizons):
            times = [f.time for f in h.frames]
            if times[0] != h.start or times[-1] != h.end or any(b <= a for a, b in pairwise(times)):
                raise ValueError(f"horizons[{j}]: frame times must increase from start to end")
            for k, f in enumerate(h.frames):
                try:
                    v = np.asarray(f.velocity, dtype=float)
                except (ValueError, TypeError):
                    raise ValueError(
                        f"horizons[{j}].frames[{k}].velocity is not a numeric array of shape {list(shape)}"
                    ) from None
                if v.shape != shape or not np.all(np.isfinite(v)):
                    raise ValueError(
                        f"horizons[{j}].frames[{k}].velocity must be finite with shape {list(shape)}, not {list(v.shape)}"
                    )
        return self

    def to_ocp(self):
        from ocp.modelling.flow import Horizon, PiecewiseField

        return PiecewiseField(
            self.grid.to_ocp(),
            [
                Horizon(
                    np.array([f.time for f in h.frames]),
                    np.stack([np.asarray(f.velocity, dtype=float) for f in h.frames]),
                )
                for h in self.horizons
            ],
        )


def _model_space(value: Any) -> str:
    """A model on a grid has one; a model on samples has none."""
    if isinstance(value, dict):
        return "grid" if "grid" in value else "samples"
    return "grid" if isinstance(value, IdentifiedModel) else "samples"


#: what simulate takes: an identify result on a grid or on samples
AnyModel = Annotated[
    Annotated[IdentifiedModel, Tag("grid")] | Annotated[SampleModel, Tag("samples")], Discriminator(_model_space)
]


class VelocityQuery(_Request):
    time: FiniteFloat
    point: Annotated[list[FiniteFloat], Field(min_length=1)]


class SimulateRequest(_Request):
    """Points (given, or ``count`` draws of ``initial`` with ``seed``) pushed through an
    identified model — given as ``model`` (an identify response) or as ``model_job`` (the id
    of a succeeded identify job) — from ``t0`` (default: its start) to each of ``times``; and
    the model's velocity at ``queries``."""

    model: AnyModel | None = Field(
        None, description="an identify result: on a grid (it has `grid`) or on samples (its horizons have `map`)"
    )
    model_job: Annotated[str, Field(pattern=r"^[0-9a-f]{32}$")] | None = Field(
        None, description="id of a succeeded identify job whose result is the model (instead of `model`)"
    )
    points: (
        Annotated[
            list[Annotated[list[FiniteFloat], Field(min_length=1)]],
            Field(min_length=1),
            _cap_length("max_samples", "number of points"),
            encodable(list[list[float]]),
        ]
        | None
    ) = None
    initial: InitialDensity | None = None
    count: Annotated[int, Field(strict=True, ge=1)] | None = None
    seed: Annotated[int, Field(strict=True, ge=0)] = 0
    t0: FiniteFloat | None = None
    times: Annotated[list[FiniteFloat], Field(min_length=1), _cap_length("max_path_steps", "number of times")]
    queries: Annotated[
        list[VelocityQuery], Field(default_factory=list), _cap_length("max_samples", "number of queries")
    ]

    @model_validator(mode="after")
    def _consistent(self):
        if (self.model is None) == (self.model_job is None):
            raise ValueError("give either model or model_job")
        if (self.points is None) == (self.initial is None):
            raise ValueError("give either points or initial (with count)")
        if self.model is not None:
            self._check_against_model()
        return self

    def with_model(self, model: IdentifiedModel | SampleModel) -> SimulateRequest:
        """This request with the model of ``model_job`` resolved, checked against it."""
        resolved = self.model_copy(update={"model": model, "model_job": None})
        try:
            resolved._check_against_model()
        except ValueError as exc:
            from ocp.errors import DomainError

            raise DomainError(f"against the model of job {self.model_job}: {exc}") from None
        return resolved

    def _check_against_model(self) -> None:
        model = self.model
        assert model is not None
        d, space = (model.grid.dim, "grid") if isinstance(model, IdentifiedModel) else (model.dim, "maps")
        if self.points is not None:
            if any(len(p) != d for p in self.points):
                raise ValueError(f"points must be {d}-dimensional, like the model's {space}")
            n = len(self.points)
        else:
            assert self.initial is not None  # points or initial: the validator requires one
            if self.initial.dim != d:
                raise ValueError(f"initial is {self.initial.dim}-dimensional, the model's {space} {d}-dimensional")
            if self.initial.kind != "samples" and self.count is None:
                raise ValueError("count is required to draw points of a gaussian or uniform initial density")
            n = len(self.initial.points) if isinstance(self.initial, SamplesDensity) else int(self.count or 0)
            limits.check("max_samples", n, "number of points")
        for i, q in enumerate(self.queries):
            if len(q.point) != d:
                raise ValueError(f"queries[{i}].point must be {d}-dimensional")
        limits.check("max_response_values", n * len(self.times) * d, "numbers in the response")
        if isinstance(model, IdentifiedModel):
            intervals = sum(len(h.frames) for h in model.horizons) + len(self.times)
            limits.check("max_simulation_steps", n * intervals, "points × integration intervals")

    def start_points(self) -> np.ndarray:
        if self.points is not None:
            return as_array(self.points)
        return initial_samples(self.initial, self.count, self.seed)[0]


class PropagatedSamples(BaseModel):
    time: float
    points: OutMatrix = Field(description="N × n propagated states x_i(t)")
    density: OutVector = Field(description="the exact PDF value at each point")
    outputs: OutMatrix = Field(description="N × p outputs y_i = h(x_i(t), t)")


class PropagateResponse(BaseModel):
    times: list[PropagatedSamples]

    @classmethod
    def of(cls, snapshots) -> PropagateResponse:
        return cls(
            times=[
                PropagatedSamples(
                    time=s.time, points=_l(s.points), density=_l(np.exp(s.log_density)), outputs=_l(s.outputs)
                )
                for s in snapshots
            ]
        )


class IdentifyFrame(BaseModel):
    time: float = Field(description="physical time t_j + s Δt_j")
    density: GridArray = Field(description="ρ(·, t), nested following grid.shape, unit mass (unbalanced: `mass`)")
    velocity: GridArray = Field(
        description="v_j(·, t) in physical time (the geodesic's velocity / Δt_j), d nested arrays"
    )
    mass: float = Field(description="∫ ρ(·, t): 1, or with `unbalanced` the mass the geodesic has at t")


class IdentifyHorizon(BaseModel):
    start: float
    end: float
    squared_distance: float = Field(
        description="W₂²(η_j, η_{j+1}) of the gridded observations (Benamou–Brenier; with `unbalanced`: WFR²)"
    )
    frames: list[IdentifyFrame]
    convergence: GeodesicConvergence
    potential_energy: float | None = POTENTIAL_ENERGY

    @classmethod
    def of(cls, r, start: float, end: float, frames: int) -> IdentifyHorizon:
        dt = end - start
        out = []
        cell = r.problem.grid.cell_volume
        for s in np.linspace(0.0, 1.0, frames):
            f = r.frame(float(s))
            out.append(
                IdentifyFrame(
                    time=start + float(s) * dt,
                    density=np.asarray(f.density, float),
                    velocity=np.asarray(f.velocity, float) / dt,
                    mass=float(np.sum(f.density) * cell),
                )
            )
        geo = GeodesicResponse.convergence_of(r)
        return cls(
            start=start,
            end=end,
            squared_distance=r.squared_distance,
            frames=out,
            convergence=geo,
            potential_energy=_potential_energy(r),
        )


class IdentifyResponse(BaseModel):
    grid: Grid
    horizons: list[IdentifyHorizon]


class SimulatedPoints(BaseModel):
    time: float
    points: OutMatrix


class SimulateResponse(BaseModel):
    times: list[SimulatedPoints]
    velocities: list[OutVector] = Field(description="v at each query (time, point), in its order")
