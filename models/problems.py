"""Problem descriptions: the request bodies of the closed-form endpoints, validated as a whole.

Each model checks what its parts cannot check alone (dimensions that must agree, counts that
must match) and converts itself into the ``ocp`` objects the solvers take.
"""

from __future__ import annotations

import math
from enum import Enum
from typing import Annotated, Optional

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from ocp.refinement import OutputMap as OcpOutputMap

from .arrays import FiniteFloat, Matrix, Vector, _cap_length, as_array, check_symmetric
from .densities import Density, Gaussian, Grid
from .systems import LinearSystem

DEFAULT_STEPS = [0.0, 0.25, 0.5, 0.75, 1.0]

Steps = Annotated[
    list[Annotated[FiniteFloat, Field(ge=0.0, le=1.0)]],
    Field(min_length=1, description="synthetic times s in [0, 1]"),
    _cap_length("max_path_steps", "number of path steps"),
]


class _Problem(BaseModel):
    model_config = ConfigDict(extra="forbid")


def _same_dim(a, b, a_name: str, b_name: str) -> None:
    if a.dim != b.dim:
        raise ValueError(f"{a_name} is {a.dim}-dimensional but {b_name} is {b.dim}-dimensional")


class WassersteinRequest(_Problem):
    source: Density
    target: Density

    @model_validator(mode="after")
    def _dims(self):
        _same_dim(self.source, self.target, "source", "target")
        return self


class BrenierMapRequest(WassersteinRequest):
    steps: Steps = Field(default_factory=lambda: list(DEFAULT_STEPS))


class Objective(str, Enum):
    """What the density feedback minimises: ``transport`` E‖x_{j+1} − x_j‖² (the paper), or
    ``control_energy`` E‖u_j‖²."""

    transport = "transport"
    control_energy = "control_energy"


class DensityFeedbackRequest(_Problem):
    systems: Annotated[list[LinearSystem], Field(min_length=1), _cap_length("max_horizons", "number of systems")]
    targets: Annotated[
        list[Gaussian], Field(min_length=2), _cap_length("max_horizons", "number of targets")
    ] = Field(description="η_0 … η_M")
    objective: Objective = Objective.transport

    @model_validator(mode="after")
    def _consistent(self):
        horizons = len(self.targets) - 1
        if len(self.systems) not in (1, horizons):
            raise ValueError(
                f"systems: give one system for all horizons or one per horizon ({horizons}), "
                f"not {len(self.systems)}"
            )
        d = self.systems[0].dim
        for i, s in enumerate(self.systems):
            if s.dim != d:
                raise ValueError(f"systems[{i}] has state dimension {s.dim}, systems[0] has {d}")
        for i, t in enumerate(self.targets):
            if t.dim != d:
                raise ValueError(f"targets[{i}] is {t.dim}-dimensional but the state dimension is {d}")
        return self


class OutputMap(_Problem):
    """Linear output map ``y = C x + offset``; ``C`` p×n."""

    C: Matrix
    offset: Optional[Vector] = None

    @model_validator(mode="after")
    def _shapes(self):
        if self.offset is not None and len(self.offset) != len(self.C):
            raise ValueError(f"offset has length {len(self.offset)} but C has {len(self.C)} rows")
        return self

    def to_ocp(self) -> OcpOutputMap:
        C = as_array(self.C)
        offset = as_array(self.offset) if self.offset is not None else as_array([0.0] * C.shape[0])
        return OcpOutputMap(C, offset)


class RefineRequest(_Problem):
    prediction: Density = Field(description="the nominal model's predicted output PDF")
    measurement: Density = Field(description="the measured output PDF, at the same physical time")
    output_map: Optional[OutputMap] = None
    steps: Steps = Field(default_factory=lambda: list(DEFAULT_STEPS))

    @model_validator(mode="after")
    def _dims(self):
        _same_dim(self.prediction, self.measurement, "prediction", "measurement")
        if self.output_map is not None and len(self.output_map.C) != self.prediction.dim:
            raise ValueError(
                f"output_map.C has {len(self.output_map.C)} rows but the outputs are "
                f"{self.prediction.dim}-dimensional"
            )
        return self


class StochasticSystem(_Problem):
    """``x_{k+1} = A x_k + B u_k + D w_k`` with ``w_k ~ N(0, I)``; ``D`` n×p, default no noise."""

    A: Matrix
    B: Matrix
    D: Optional[Matrix] = None

    @model_validator(mode="after")
    def _shapes(self):
        n = len(self.A)
        if len(self.A[0]) != n:
            raise ValueError(f"A must be square, got {n}×{len(self.A[0])}")
        if len(self.B) != n:
            raise ValueError(f"B has {len(self.B)} rows but A is {n}×{n}")
        if self.D is not None and len(self.D) != n:
            raise ValueError(f"D has {len(self.D)} rows but A is {n}×{n}")
        return self

    @property
    def dim(self) -> int:
        return len(self.A)

    def to_ocp(self):
        from ocp.covariance_steering import StochasticSystem as Ocp

        A, B = as_array(self.A), as_array(self.B)
        D = as_array(self.D) if self.D is not None else np.zeros((A.shape[0], 1))
        return Ocp(A, B, D)


class TerminalCondition(str, Enum):
    """``exact``: x_N ~ N(μ_f, Σ_f); ``bounded``: μ_N = μ_f and Σ_N ⪯ Σ_f."""

    exact = "exact"
    bounded = "bounded"


class SteeringMethod(str, Enum):
    """``ipopt``: the Cholesky-factor NLP by IPOPT (certified by the dual); ``dual``: Newton
    ascent on the dual of the convex relaxation (faster, no symbolic build)."""

    ipopt = "ipopt"
    dual = "dual"


class CovarianceSteeringRequest(_Problem):
    system: Optional[StochasticSystem] = Field(None, description="one system for every step")
    systems: Optional[
        Annotated[list[StochasticSystem], Field(min_length=1), _cap_length("max_steering_steps", "number of systems")]
    ] = Field(None, description="one system per step (LTV); instead of system")
    steps: Annotated[int, Field(strict=True, ge=1, description="horizon N")]
    initial: Gaussian
    target: Gaussian
    terminal: TerminalCondition = TerminalCondition.exact
    control_weight: Optional[Matrix] = Field(None, description="R, m×m positive definite; default I")
    state_weight: Optional[Matrix] = Field(None, description="Q, n×n positive semidefinite; default none")
    method: SteeringMethod = SteeringMethod.ipopt

    @model_validator(mode="after")
    def _consistent(self):
        from . import limits

        limits.check("max_steering_steps", self.steps, "number of steps")
        if (self.system is None) == (self.systems is None):
            raise ValueError("give either system (one for all steps) or systems (one per step)")
        systems = self.systems or [self.system]
        if self.systems is not None and len(self.systems) != self.steps:
            raise ValueError(f"systems: {len(self.systems)} systems for {self.steps} steps")
        n, m = systems[0].dim, len(systems[0].B[0])
        p = len(systems[0].D[0]) if systems[0].D is not None else None
        for i, s in enumerate(systems):
            if s.dim != n or len(s.B[0]) != m or (len(s.D[0]) if s.D is not None else None) != p:
                raise ValueError(f"systems[{i}] has other dimensions than systems[0]")
        for name in ("initial", "target"):
            if getattr(self, name).dim != n:
                raise ValueError(f"{name} is {getattr(self, name).dim}-dimensional but the state is {n}-dimensional")
        for name, size in (("control_weight", m), ("state_weight", n)):
            W = getattr(self, name)
            if W is not None and (len(W) != size or len(W[0]) != size):
                raise ValueError(f"{name} must be {size}×{size}")
            if W is not None:
                check_symmetric(as_array(W), name)
        return self

    def to_ocp(self):
        from ocp.covariance_steering import CovarianceSteeringProblem

        systems = [s.to_ocp() for s in self.systems] if self.systems else [self.system.to_ocp()] * self.steps
        g0, gf = self.initial.to_ocp(), self.target.to_ocp()
        sym = lambda W: None if W is None else 0.5 * (as_array(W) + as_array(W).T)  # noqa: E731
        return CovarianceSteeringProblem(
            tuple(systems), g0.mean, g0.cov, gf.mean, gf.cov, self.terminal.value,
            sym(self.control_weight), sym(self.state_weight),
        )


class GeodesicMethod(str, Enum):
    """``proximal``: Douglas–Rachford splitting (Papadakis, Peyré & Oudet), coarse to fine —
    any grid; ``ipopt``: the same discretisation solved exactly by IPOPT — small grids and
    1-D, the accurate reference."""

    proximal = "proximal"
    ipopt = "ipopt"


class GeodesicRequest(_Problem):
    """Two densities and the grid of the geodesic. Densities that are not grid densities are
    put on ``grid``: a Gaussian by its PDF at the cell centres (truncated to the box), samples
    with ``density`` values by linear interpolation of those values, samples with weights (or
    none) by binning each point's mass into its cell."""

    source: Density
    target: Density
    grid: Optional[Grid] = Field(None, description="required unless both densities are grid densities on one grid")
    time_steps: Annotated[int, Field(strict=True, ge=1, le=4096)] = Field(
        32, description="T, the number of steps of the synthetic time s ∈ [0, 1]"
    )
    method: GeodesicMethod = GeodesicMethod.proximal
    tolerance: Optional[Annotated[FiniteFloat, Field(gt=0, le=0.1)]] = Field(
        None, description="proximal: on the relative residual and W₂² change (default 3e-4); ipopt: KKT (default 1e-8)"
    )
    max_iterations: Optional[Annotated[int, Field(strict=True, ge=1, le=100_000)]] = None
    frames: Steps = Field(default_factory=lambda: list(DEFAULT_STEPS), description="the s to return")

    @model_validator(mode="after")
    def _consistent(self):
        from . import limits

        _same_dim(self.source, self.target, "source", "target")
        grid = self.resolved_grid()
        if grid.dim != self.source.dim:
            raise ValueError(f"the grid is {grid.dim}-dimensional but the densities are {self.source.dim}-dimensional")
        cells = math.prod(grid.shape)
        if self.method is GeodesicMethod.ipopt:
            limits.check("max_ipopt_space_time_cells", cells * self.time_steps, "grid cells × time steps")
        else:
            limits.check("max_space_time_cells", cells * self.time_steps, "grid cells × time steps")
        limits.check("max_frame_values", len(self.frames) * cells * (1 + grid.dim), "numbers in the frames")
        return self

    def resolved_grid(self) -> Grid:
        if self.grid is not None:
            return self.grid
        grids = [d.grid for d in (self.source, self.target) if d.kind == "grid"]
        if len(grids) == 2 and grids[0] == grids[1]:
            return grids[0]
        raise ValueError("grid is required unless source and target are grid densities on the same grid")

    def to_ocp(self):
        """The :class:`ocp.geodesic.BenamouBrenierProblem` (rasterising as documented)."""
        from ocp.errors import DomainError
        from ocp.geodesic import BenamouBrenierProblem

        grid = self.resolved_grid().to_ocp()
        values = {}
        for name in ("source", "target"):
            try:
                values[name] = getattr(self, name).on_grid(grid).values
            except DomainError as exc:
                raise type(exc)(f"{name}: {exc.detail}", (name, *exc.loc)) from None
        return BenamouBrenierProblem(grid, values["source"], values["target"], self.time_steps)
