"""Problems 1.2 and 1.3: data-driven models and their refinement."""

from typing import Annotated

import asyncio

from fastapi import APIRouter, Body, Depends, Request, Response

from models.problems import IdentifyRequest, PropagateRequest, RefineRequest, SimulateRequest
from ocp.refinement import refine as solve_refine

from .. import examples, solves
from ..schemas import IdentifyResponse, PropagateResponse, RefineResponse, SimulateResponse
from ..workers import SolverPool
from . import ERRORS, json_from_worker, solver_pool

router = APIRouter(prefix="/v1/models", tags=["models"], responses=ERRORS)


@router.post("/refine", summary="Refine a model's output map by the Brenier map (Problem 1.3)")
async def refine(
    body: Annotated[RefineRequest, Body(openapi_examples=examples.REFINE)],
    pool: SolverPool = Depends(solver_pool),
) -> RefineResponse:
    """The Brenier map β from the predicted to the measured output PDF, the refined output map
    β∘h (Gaussians with a linear output map) and the synthetic-time path between them."""
    result = await pool.run(
        solve_refine,
        body.prediction.to_ocp(),
        body.measurement.to_ocp(),
        None if body.output_map is None else body.output_map.to_ocp(),
        body.steps,
    )
    return RefineResponse.of(result)


@router.post("/propagate", summary="Propagate a density through a system (Liouville, exact PDF values)",
             response_model=PropagateResponse)
async def propagate(
    body: Annotated[PropagateRequest, Body(openapi_examples=examples.PROPAGATE)],
    request: Request,
    pool: SolverPool = Depends(solver_pool),
) -> Response:
    """Samples of the initial density and their PDF values carried along the characteristics of
    ẋ = f(x, t): d log ξ/dt = −∇·f (the divergence from CasADi's Jacobian), integrated by
    DOP853 (relative tolerance 1e-10); the outputs y = h(x, t) at every requested time."""
    return await json_from_worker(request, pool, solves.propagate_json, body)


@router.post("/identify", summary="Per-horizon Benamou–Brenier models from observed densities (Problem 1.2)",
             response_model=IdentifyResponse)
async def identify(
    body: Annotated[IdentifyRequest, Body(openapi_examples=examples.IDENTIFY)],
    request: Request,
    pool: SolverPool = Depends(solver_pool),
) -> Response:
    """For each horizon [t_j, t_{j+1}] the geodesic between the gridded η_j and η_{j+1}: its
    frames at t_j + s Δt_j with the velocity in physical time (v / Δt_j) and W₂². The
    horizons are independent and solved in parallel by the worker processes."""
    limit = request.app.state.settings.solver_time_limit
    parts = await asyncio.gather(*[pool.run(solves.identify_horizon_json, body, j, limit) for j in range(body.horizons)])
    grid = body.grid.model_dump_json().encode()
    return Response(content=b'{"grid":' + grid + b',"horizons":[' + b",".join(parts) + b"]}", media_type="application/json")


@router.post("/simulate", summary="Push points through an identified model", response_model=SimulateResponse)
async def simulate(
    body: Annotated[SimulateRequest, Body(openapi_examples=examples.SIMULATE)],
    request: Request,
    pool: SolverPool = Depends(solver_pool),
) -> Response:
    """Trajectories of the points under the identified piecewise-in-time field (multilinear in
    x, linear in t between frames; classical Runge–Kutta), at each requested time; and v at
    each query (time, point)."""
    return await json_from_worker(request, pool, solves.simulate_json, body)
