"""Problem 1.1: density feedback for linear systems and Gaussian targets."""

from typing import Annotated

from fastapi import APIRouter, Body, Depends, Request

from models.problems import CovarianceSteeringRequest, DensityFeedbackRequest
from ocp.covariance_steering import steer
from ocp.feedback import density_feedback as solve_density_feedback

from .. import examples
from ..schemas import CovarianceSteeringResponse, DensityFeedbackResponse, FeedbackHorizonResult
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


@router.post("/covariance-steering", summary="Multi-step covariance steering (CasADi/IPOPT, OSQP)")
async def covariance_steering(
    body: Annotated[CovarianceSteeringRequest, Body(openapi_examples=examples.COVARIANCE_STEERING)],
    request: Request,
    pool: SolverPool = Depends(solver_pool),
) -> CovarianceSteeringResponse:
    """Minimum expected control effort from N(μ0, Σ0) to N(μf, Σf) in N steps of
    ``x⁺ = A x + B u + D w``, with ``u_k = K_k (x_k − μ_k) + v_k``: the mean by a QP (OSQP), the
    covariance by an NLP in Cholesky factors (IPOPT). Non-convergence is reported in ``status``."""
    result = await pool.run(steer, body.to_ocp(), request.app.state.settings.solver_time_limit, body.method.value)
    return CovarianceSteeringResponse.of(result)
