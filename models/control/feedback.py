"""``POST /v1/control/density-feedback``: Problem 1.1 one horizon at a time, for Gaussian targets
(the affine feedback) or any others (the feedback of the Brenier map)."""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated, Any

import numpy as np
from pydantic import (
    BaseModel,
    Discriminator,
    Field,
    Tag,
    model_validator,
)

from models.arrays import (
    FieldError,
    _cap_length,
    as_array,
)
from models.base import (
    AffineMap,
    OutMatrix,
    OutVector,
    _l,
    _Request,
)
from models.control.policies import LP_CELLS, GridPolicyResult, SamplesPolicyResult, _policy_result
from models.densities import Gaussian, GridDensity, SamplesDensity
from models.systems import LinearSystem


def _target_kind(value: Any) -> str:
    kind = value.get("kind") if isinstance(value, dict) else getattr(value, "kind", None)
    return kind if kind in ("samples", "grid") else "gaussian"


#: a target: a Gaussian with or without ``kind`` (as before), or samples or a grid density, told
#: apart by ``kind`` so that an error names the one that was meant
FeedbackTarget = Annotated[
    Annotated[Gaussian, Tag("gaussian")]
    | Annotated[SamplesDensity, Tag("samples")]
    | Annotated[GridDensity, Tag("grid")],
    Discriminator(_target_kind),
]


class Objective(StrEnum):
    """What the density feedback minimises: ``transport`` E‖x_{j+1} − x_j‖² (the paper), or
    ``control_energy`` E‖u_j‖²."""

    transport = "transport"
    control_energy = "control_energy"


class DensityFeedbackRequest(_Request):
    systems: Annotated[list[LinearSystem], Field(min_length=1), _cap_length("max_horizons", "number of systems")]
    targets: Annotated[list[FeedbackTarget], Field(min_length=2), _cap_length("max_horizons", "number of targets")] = (
        Field(
            description="η_0 … η_M, all of one kind: Gaussians ({mean, cov}, with or without kind) or any Density "
            "kind (grids all on one grid)"
        )
    )
    objective: Objective = Objective.transport

    @model_validator(mode="after")
    def _consistent(self):
        from models import limits

        horizons = len(self.targets) - 1
        if len(self.systems) not in (1, horizons):
            raise ValueError(
                f"systems: give one system for all horizons or one per horizon ({horizons}), not {len(self.systems)}"
            )
        d = self.systems[0].dim
        for i, s in enumerate(self.systems):
            if s.dim != d:
                raise ValueError(f"systems[{i}] has state dimension {s.dim}, systems[0] has {d}")
        for i, t in enumerate(self.targets):
            if t.dim != d:
                raise ValueError(f"targets[{i}] is {t.dim}-dimensional but the state dimension is {d}")
        kinds = [self.kind_of(t) for t in self.targets]
        for i, k in enumerate(kinds):
            if k != kinds[0]:
                raise FieldError(
                    ("targets", i), f"targets must be of one kind: targets[0] is {kinds[0]}, targets[{i}] {k}"
                )
        if kinds[0] != "gaussian" and self.objective is Objective.control_energy:
            raise FieldError(
                ("objective",),
                "control_energy is served for Gaussian targets; for others the least-energy steering is "
                "POST /v1/control/density-steering with steps 1",
            )
        if kinds[0] == "grid":
            for i, t in enumerate(self.targets):
                if getattr(t, "grid", None) != getattr(self.targets[0], "grid", None):
                    raise FieldError(
                        ("targets", i, "grid"), f"grid targets must be on one grid: targets[{i}] is not on targets[0]'s"
                    )
            if self.grid_method() == "lp":
                for i, t in enumerate(self.targets):
                    limits.check(
                        "max_samples",
                        int(np.count_nonzero(as_array(getattr(t, "values", [])))),
                        f"number of targets[{i}] cells with mass (lp)",
                    )
        return self

    @staticmethod
    def kind_of(target) -> str:
        return getattr(target, "kind", None) or "gaussian"

    def grid_method(self) -> str:
        """Grids: the exact LP on the cell masses while every target has at most ``LP_CELLS``
        cells with mass, the static engine beyond."""
        cells = max(int(np.count_nonzero(as_array(getattr(t, "values", [])))) for t in self.targets)
        return "lp" if cells <= LP_CELLS else "static"


class FeedbackHorizonResult(BaseModel):
    """Gaussian targets: the affine feedback (``gain``, ``feedforward``, ``transport_map`` and their
    residuals). Other targets: instead of those a ``policy`` (kind ``samples`` or ``grid``, one step)
    with the feedback u_j(x) = B_j⁺ (T_j(x) − A_j x) of the Brenier map T_j, and the ``method``
    that found the map."""

    index: int = Field(description="horizon j, from η_j to η_{j+1}")
    exists: bool = Field(description="an exact feedback realising the map exists")
    unique: bool = Field(description="B_j has full column rank, so the feedback is unique")
    gain: OutMatrix | None = Field(
        None, description="K_j, m×d: u_j = gain @ x_j + feedforward", exclude_if=lambda v: v is None
    )
    feedforward: OutVector | None = Field(None, description="κ_j, length m", exclude_if=lambda v: v is None)
    transport_map: AffineMap | None = Field(
        None, description="the closed loop x_{j+1} = (A + BK) x_j + Bκ", exclude_if=lambda v: v is None
    )
    policy: Annotated[SamplesPolicyResult | GridPolicyResult, Field(discriminator="kind")] | None = Field(
        None,
        description="non-Gaussian targets: the feedback at the source's points (samples: states[0] the points, "
        "states[1] where the closed loop sends them) or at the grid's cell centres",
        exclude_if=lambda v: v is None,
    )
    method: str | None = Field(
        None, description="non-Gaussian targets: how the map was found (lp, static)", exclude_if=lambda v: v is None
    )
    residual: float = Field(
        description="W₂ between the closed loop's push-forward of η_j and η_{j+1}; 0 up to rounding when a "
        "Gaussian feedback exists (grids: the map's own discretisation error remains)"
    )
    gain_residual: float | None = Field(
        None, description="‖(I − BB⁺)(G − A)‖_F, the part of the map B cannot reach", exclude_if=lambda v: v is None
    )
    feedforward_residual: float | None = Field(None, description="‖(I − BB⁺) g‖", exclude_if=lambda v: v is None)
    leftover: float | None = Field(
        None,
        description="non-Gaussian targets: max over the source's support of ‖(I − BB⁺)(T(x) − Ax)‖, the part of "
        "the map B cannot reach",
        exclude_if=lambda v: v is None,
    )
    cost: float = Field(description="the objective's value under the returned feedback")
    transport_cost: float = Field(description="E‖x_{j+1} − x_j‖²")
    control_energy: float = Field(description="E‖u_j‖²")

    @classmethod
    def of(cls, h) -> FeedbackHorizonResult:
        from ocp.control.density_steering.feedback import MapFeedbackHorizon

        if isinstance(h, MapFeedbackHorizon):
            return cls(
                index=h.index,
                exists=h.exists,
                unique=h.unique,
                policy=_policy_result(h.policy),
                method=h.method,
                residual=h.residual,
                leftover=h.leftover,
                cost=h.cost,
                transport_cost=h.transport_cost,
                control_energy=h.control_energy,
            )
        return cls(
            index=h.index,
            exists=h.exists,
            unique=h.unique,
            gain=_l(h.gain),
            feedforward=_l(h.feedforward),
            transport_map=AffineMap.of(h.closed_loop_matrix, h.closed_loop_offset),
            residual=h.residual,
            gain_residual=h.gain_residual,
            feedforward_residual=h.feedforward_residual,
            cost=h.cost,
            transport_cost=h.transport_cost,
            control_energy=h.control_energy,
        )


class DensityFeedbackResponse(BaseModel):
    horizons: list[FeedbackHorizonResult]
