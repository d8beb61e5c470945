"""Problems 1.2 and 1.3: data-driven models and their refinement."""

from typing import Annotated

from fastapi import APIRouter, Body, Depends

from models.problems import RefineRequest
from ocp.refinement import refine as solve_refine

from .. import examples
from ..schemas import RefineResponse
from ..workers import SolverPool
from . import ERRORS, solver_pool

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
