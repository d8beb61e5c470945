"""Wasserstein distances and Brenier maps between any two supported densities."""

from typing import Annotated

from fastapi import APIRouter, Body, Depends, Request, Response

from models.problems import BrenierMapRequest, GeodesicRequest, WassersteinRequest
from ocp import distances

from .. import examples, solves
from ..schemas import BrenierMapResponse, GeodesicResponse, WassersteinResponse
from ..workers import SolverPool
from . import ERRORS, json_from_worker, solver_pool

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


@router.post(
    "/transport/geodesic",
    summary="Benamou–Brenier geodesic between two densities on a grid",
    response_model=GeodesicResponse,
)
async def geodesic(
    body: Annotated[GeodesicRequest, Body(openapi_examples=examples.GEODESIC)],
    request: Request,
    pool: SolverPool = Depends(solver_pool),
) -> Response:
    """The curve ρ(·, s), s ∈ [0, 1], of least kinetic energy from ``source`` to ``target``,
    with its velocity v(·, s) and W₂², on the staggered space-time grid of Papadakis, Peyré &
    Oudet with T = ``time_steps``. Densities other than grid densities are put on ``grid``
    (Gaussians by their PDF at the cell centres, samples with PDF values by linear
    interpolation, weighted samples by binning). A solve that stops at its iteration or time
    limit returns its last iterate with ``convergence.converged: false``."""
    return await json_from_worker(request, pool, solves.geodesic_json, body)
