"""Wasserstein distances and Brenier maps between any two supported densities."""

from fastapi import APIRouter, Request, Response

from models.problems import BrenierMapRequest, GeodesicRequest, WassersteinRequest

from .. import examples
from ..schemas import BrenierMapResponse, GeodesicResponse, WassersteinResponse
from . import ERRORS, request_body, solve

router = APIRouter(prefix="/v1", tags=["transport"], responses=ERRORS)


@router.post("/wasserstein", summary="2-Wasserstein distance between two densities",
             response_model=WassersteinResponse,
             openapi_extra=request_body(WassersteinRequest, examples.WASSERSTEIN))
async def wasserstein(request: Request) -> Response:
    """W₂ by the Bures closed form (two Gaussians), the exact network-simplex LP (weighted
    samples, any d), the quantile formula (1-D) or on cell centres (grids); ``method`` says which."""
    return await solve(request, "wasserstein")


@router.post("/brenier-map", summary="Brenier map and displacement interpolation", response_model=BrenierMapResponse,
             openapi_extra=request_body(BrenierMapRequest, examples.BRENIER))
async def brenier_map(request: Request) -> Response:
    """For Gaussians the affine map ``x ↦ μ1 + Γ(x − μ0)`` and McCann's interpolants (mean,
    cov) at each ``s``; for samples the barycentric projection of the optimal plan."""
    return await solve(request, "brenier_map")


@router.post(
    "/transport/geodesic",
    summary="Benamou–Brenier geodesic between two densities on a grid",
    response_model=GeodesicResponse,
    openapi_extra=request_body(GeodesicRequest, examples.GEODESIC),
)
async def geodesic(request: Request) -> Response:
    """The curve ρ(·, s), s ∈ [0, 1], of least kinetic energy from ``source`` to ``target``,
    with its velocity v(·, s) and W₂², on the staggered space-time grid of Papadakis, Peyré &
    Oudet with T = ``time_steps``. Densities other than grid densities are put on ``grid``
    (Gaussians by their PDF at the cell centres, samples with PDF values by linear
    interpolation, weighted samples by binning). A solve that stops at its iteration or time
    limit returns its last iterate with ``convergence.converged: false``."""
    return await solve(request, "geodesic")
