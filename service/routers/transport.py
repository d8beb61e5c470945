"""Wasserstein distances and Brenier maps between any two supported densities."""

from typing import Annotated

from fastapi import APIRouter, Body, Depends

from models.problems import BrenierMapRequest, WassersteinRequest
from ocp import distances

from .. import examples
from ..schemas import BrenierMapResponse, WassersteinResponse
from ..workers import SolverPool
from . import ERRORS, solver_pool

router = APIRouter(prefix="/v1", tags=["transport"], responses=ERRORS)


@router.post("/wasserstein", summary="2-Wasserstein distance between two densities")
async def wasserstein(
    body: Annotated[WassersteinRequest, Body(openapi_examples=examples.WASSERSTEIN)],
    pool: SolverPool = Depends(solver_pool),
) -> WassersteinResponse:
    """W₂ by the Bures closed form (two Gaussians), the exact network-simplex LP (weighted
    samples, any d), the quantile formula (1-D) or on cell centres (grids); ``method`` says which."""
    result = await pool.run(distances.wasserstein, body.source.to_ocp(), body.target.to_ocp())
    return WassersteinResponse.of(result)


@router.post("/brenier-map", summary="Brenier map and displacement interpolation")
async def brenier_map(
    body: Annotated[BrenierMapRequest, Body(openapi_examples=examples.BRENIER)],
    pool: SolverPool = Depends(solver_pool),
) -> BrenierMapResponse:
    """For Gaussians the affine map ``x ↦ μ1 + Γ(x − μ0)`` and McCann's interpolants (mean,
    cov) at each ``s``; for samples the barycentric projection of the optimal plan."""
    result = await pool.run(distances.brenier, body.source.to_ocp(), body.target.to_ocp(), body.steps)
    return BrenierMapResponse.of(result)
