"""Problem descriptions: the request bodies of the closed-form endpoints, validated as a whole.

Each model checks what its parts cannot check alone (dimensions that must agree, counts that
must match) and converts itself into the ``ocp`` objects the solvers take.
"""

from __future__ import annotations

from enum import Enum
from typing import Annotated, Optional

from pydantic import BaseModel, ConfigDict, Field, model_validator

from ocp.refinement import OutputMap as OcpOutputMap

from .arrays import FiniteFloat, Matrix, Vector, _cap_length, as_array
from .densities import Density, Gaussian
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
