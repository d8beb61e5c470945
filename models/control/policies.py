"""The policies a steering answer carries, as the API writes them: affine, per sample, or a
feedback on a grid."""

from __future__ import annotations

from typing import Literal

from pydantic import (
    BaseModel,
    Field,
)

from models.base import (
    GridArray,
    OutMatrix,
    OutVector,
    _l,
)
from models.densities import Grid

#: grids: ``auto`` takes the exact LP while each density has at most this many cells with mass
#: (density steering: :func:`ocp.core.grid.with_mass`; density feedback: its nonzero cells)
LP_CELLS = 1536


class AffinePolicyResult(BaseModel):
    kind: Literal["affine"] = "affine"
    gains: list[OutMatrix] = Field(description="K_k, N × (m×d): u_k = gains[k] @ (x_k − means[k]) + feedforward[k]")
    feedforward: list[OutVector] = Field(description="v_k, N × m")
    means: list[OutVector] = Field(description="μ_k, N+1 × d")
    covariances: list[OutMatrix] = Field(description="Σ_k, N+1 × (d×d)")


class SamplesPolicyResult(BaseModel):
    kind: Literal["samples"] = "samples"
    states: list[OutMatrix] = Field(
        description="N+1 × (n×d): each initial sample's path; states[0] the initial points in their order, "
        "states[N] the target point each is sent to (the barycentre of those its mass goes to where the plan splits it)"
    )
    controls: list[OutMatrix] = Field(description="N × (n×m): the inputs of each path")


class GridPolicyResult(BaseModel):
    kind: Literal["grid"] = "grid"
    grid: Grid
    controls: list[GridArray] = Field(
        description="N × (m arrays nested following grid.shape): the feedback u_k at the cell centres, "
        "multilinear between them, the nearest centre's value outside them"
    )


def _policy_result(p) -> SamplesPolicyResult | GridPolicyResult:
    from ocp.control.density_steering import GridPolicy

    if isinstance(p, GridPolicy):
        g = p.grid
        return GridPolicyResult(
            grid=Grid.model_construct(lower=list(g.lower), upper=list(g.upper), shape=list(g.shape)),
            controls=list(p.controls),
        )
    return SamplesPolicyResult(states=_l(p.states), controls=_l(p.controls))
