"""Problem 1.1: density feedback for linear systems and Gaussian targets."""

from typing import Annotated

from fastapi import APIRouter, Body, Depends

from models.problems import DensityFeedbackRequest
from ocp.feedback import density_feedback as solve_density_feedback

from .. import examples
from ..schemas import DensityFeedbackResponse, FeedbackHorizonResult
from ..workers import SolverPool
from . import ERRORS, solver_pool

router = APIRouter(prefix="/v1/control", tags=["control"], responses=ERRORS)


@router.post("/density-feedback", summary="Affine feedback realising the Brenier map (Problem 1.1)")
async def density_feedback(
    body: Annotated[DensityFeedbackRequest, Body(openapi_examples=examples.DENSITY_FEEDBACK)],
    pool: SolverPool = Depends(solver_pool),
) -> DensityFeedbackResponse:
    """Per horizon j, ``u_j = K_j x_j + κ_j`` with ``A_j + B_j K_j = G`` and ``B_j κ_j = g`` for
    the map (G, g) the objective calls for; existence, uniqueness and the residual reported."""
    horizons = await pool.run(
        solve_density_feedback,
        [s.to_ocp() for s in body.systems],
        [t.to_ocp() for t in body.targets],
        body.objective.value,
    )
    return DensityFeedbackResponse(horizons=[FeedbackHorizonResult.of(h) for h in horizons])
