"""Problem 1.1: density feedback for linear systems and Gaussian targets."""

from fastapi import APIRouter, Request, Response

from models.problems import CovarianceSteeringRequest, DensityFeedbackRequest

from .. import examples
from ..schemas import CovarianceSteeringResponse, DensityFeedbackResponse
from . import ERRORS, request_body, solve

router = APIRouter(prefix="/v1/control", tags=["control"], responses=ERRORS)


@router.post("/density-feedback", summary="Affine feedback realising the Brenier map (Problem 1.1)",
             response_model=DensityFeedbackResponse,
             openapi_extra=request_body(DensityFeedbackRequest, examples.DENSITY_FEEDBACK))
async def density_feedback(request: Request) -> Response:
    """Per horizon j, ``u_j = K_j x_j + κ_j`` with ``A_j + B_j K_j = G`` and ``B_j κ_j = g`` for
    the map (G, g) the objective calls for; existence, uniqueness and the residual reported."""
    return await solve(request, "density_feedback")


@router.post("/covariance-steering", summary="Multi-step covariance steering (CasADi/IPOPT, OSQP)",
             response_model=CovarianceSteeringResponse,
             openapi_extra=request_body(CovarianceSteeringRequest, examples.COVARIANCE_STEERING))
async def covariance_steering(request: Request) -> Response:
    """Minimum expected control effort from N(μ0, Σ0) to N(μf, Σf) in N steps of
    ``x⁺ = A x + B u + D w``, with ``u_k = K_k (x_k − μ_k) + v_k``: the mean by a QP (OSQP), the
    covariance by an NLP in Cholesky factors (IPOPT). Non-convergence is reported in ``status``."""
    return await solve(request, "covariance_steering")
