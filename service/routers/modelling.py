"""Problems 1.2 and 1.3: data-driven models and their refinement."""

from fastapi import APIRouter, Request, Response

from models.problems import IdentifyRequest, PropagateRequest, RefineRequest, SimulateRequest

from .. import examples
from ..schemas import IdentifyResponse, PropagateResponse, RefineResponse, SimulateResponse
from . import ERRORS, request_body, solve

router = APIRouter(prefix="/v1/models", tags=["models"], responses=ERRORS)


@router.post("/refine", summary="Refine a model's output map by the Brenier map (Problem 1.3)",
             response_model=RefineResponse,
             openapi_extra=request_body(RefineRequest, examples.REFINE))
async def refine(request: Request) -> Response:
    """The Brenier map β from the predicted to the measured output PDF, the refined output map
    β∘h (Gaussians with a linear output map) and the synthetic-time path between them."""
    return await solve(request, "refine")


@router.post("/propagate", summary="Propagate a density through a system (Liouville, exact PDF values)",
             response_model=PropagateResponse,
             openapi_extra=request_body(PropagateRequest, examples.PROPAGATE))
async def propagate(request: Request) -> Response:
    """Samples of the initial density and their PDF values carried along the characteristics of
    ẋ = f(x, t): d log ξ/dt = −∇·f (the divergence from CasADi's Jacobian), integrated by
    DOP853 (relative tolerance 1e-10); the outputs y = h(x, t) at every requested time."""
    return await solve(request, "propagate")


@router.post("/identify", summary="Per-horizon Benamou–Brenier models from observed densities (Problem 1.2)",
             response_model=IdentifyResponse,
             openapi_extra=request_body(IdentifyRequest, examples.IDENTIFY))
async def identify(request: Request) -> Response:
    """For each horizon [t_j, t_{j+1}] the geodesic between the gridded η_j and η_{j+1}: its
    frames at t_j + s Δt_j with the velocity in physical time (v / Δt_j) and W₂². The
    horizons are independent and solved in parallel by the worker processes."""
    return await solve(request, "identify")


@router.post("/simulate", summary="Push points through an identified model", response_model=SimulateResponse,
             openapi_extra=request_body(SimulateRequest, examples.SIMULATE))
async def simulate(request: Request) -> Response:
    """Trajectories of the points under the identified piecewise-in-time field (multilinear in
    x, linear in t between frames; classical Runge–Kutta), at each requested time; and v at
    each query (time, point)."""
    return await solve(request, "simulate")
