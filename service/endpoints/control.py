"""Control endpoints (Problem 1.1): density feedback and covariance steering — their costs, solve
functions, examples and registry entries.
"""

from __future__ import annotations

from models.control import (
    CovarianceSteeringRequest,
    CovarianceSteeringResponse,
    DensityFeedbackRequest,
    DensityFeedbackResponse,
    FeedbackHorizonResult,
    SteeringMethod,
    TerminalCondition,
)
from ocp.control.covariance_steering import steer
from ocp.control.feedback import density_feedback
from service.endpoints.common import _I2, BASE_COST, finite
from service.endpoints.registry import Endpoint, Example, register


def density_feedback_cost(body: DensityFeedbackRequest) -> float:
    n = body.targets[0].dim
    return BASE_COST + 1e-8 * len(body.targets) * n**3


def covariance_steering_cost(body: CovarianceSteeringRequest) -> float:
    """``ipopt``, the NLP's build and solve: ≈ 0.05 s + 2e-4 s × N·n³ (n = 8, N = 80: 8 s; n = 2,
    N = 10: 0.07 s). ``dual`` and ``auto``: Newton on the dual, ≈ 0.02 s + 1.5e-6 s × N·n³ for an
    exact terminal (n = 16, N = 128: 0.8 s) and 30× that for a bounded one whose bound is not
    active in every direction (its barrier: n = 16, N = 128: 20 s)."""
    n = body.initial.dim
    if body.method is SteeringMethod.ipopt:
        return 0.05 + 2e-4 * body.steps * n**3
    per = 1.5e-6 * (30 if body.terminal is TerminalCondition.bounded else 1)
    return 0.02 + per * body.steps * n**3


def density_feedback_json(body: DensityFeedbackRequest, time_limit: float) -> bytes:
    horizons = finite(
        density_feedback([s.to_ocp() for s in body.systems], [t.to_ocp() for t in body.targets], body.objective.value)
    )
    return DensityFeedbackResponse(horizons=[FeedbackHorizonResult.of(h) for h in horizons]).model_dump_json().encode()


def covariance_steering_json(body: CovarianceSteeringRequest, time_limit: float) -> bytes:
    problem = body.to_ocp()
    result = finite(steer(problem, time_limit, body.method.value))
    return CovarianceSteeringResponse.of(result, problem.chance_constraints).model_dump_json().encode()


DENSITY_FEEDBACK = {
    "double_integrator": Example(
        summary="One horizon, fully actuated",
        value={
            "systems": [{"A": [[1.0, 0.1], [0.0, 1.0]], "B": _I2}],
            "targets": [
                {"mean": [0.0, 0.0], "cov": _I2},
                {"mean": [1.0, 0.0], "cov": [[0.5, 0.1], [0.1, 0.3]]},
            ],
            "objective": "transport",
        },
    ),
    "underactuated": Example(
        summary="Rank-deficient B: existence is tested",
        value={
            "systems": [{"A": [[1.0, 0.1], [0.0, 1.0]], "B": [[0.0], [1.0]]}],
            "targets": [
                {"mean": [0.0, 0.0], "cov": _I2},
                {"mean": [0.0, 1.0], "cov": [[2.0, 0.0], [0.0, 1.0]]},
            ],
        },
    ),
}

COVARIANCE_STEERING = {
    "double_integrator": Example(
        summary="Steer a noisy double integrator to a tighter Gaussian in 20 steps",
        value={
            "system": {"A": [[1.0, 0.1], [0.0, 1.0]], "B": [[0.005], [0.1]], "D": [[0.01, 0.0], [0.0, 0.01]]},
            "steps": 20,
            "initial": {"mean": [1.0, 0.0], "cov": [[1.0, 0.0], [0.0, 1.0]]},
            "target": {"mean": [0.0, 0.0], "cov": [[0.1, 0.0], [0.0, 0.1]]},
            "terminal": "exact",
        },
    ),
    "bounded": Example(
        summary="Terminal covariance bounded by Σ_f",
        value={
            "system": {"A": [[1.0, 0.1], [0.0, 1.0]], "B": [[0.005], [0.1]]},
            "steps": 10,
            "initial": {"mean": [1.0, 0.0], "cov": [[1.0, 0.0], [0.0, 1.0]]},
            "target": {"mean": [0.0, 0.0], "cov": [[0.2, 0.0], [0.0, 0.2]]},
            "terminal": "bounded",
        },
    ),
}

# -- the entries ------------------------------------------------------------------------------

register(
    Endpoint(
        "density_feedback",
        "/v1/control/density-feedback",
        "control",
        "Affine feedback realising the Brenier map (Problem 1.1)",
        "Per horizon j, ``u_j = K_j x_j + κ_j`` with ``A_j + B_j K_j = G`` and ``B_j κ_j = g`` for the "
        "map (G, g) the objective calls for; existence, uniqueness and the residual reported.",
        DensityFeedbackRequest,
        DensityFeedbackResponse,
        density_feedback_json,
        DENSITY_FEEDBACK,
        density_feedback_cost,
    )
)

register(
    Endpoint(
        "covariance_steering",
        "/v1/control/covariance-steering",
        "control",
        "Multi-step covariance steering (CasADi/IPOPT, OSQP)",
        "Minimum expected control effort from N(μ0, Σ0) to N(μf, Σf) in N steps of "
        "``x⁺ = A x + B u + D w``, with ``u_k = K_k (x_k − μ_k) + v_k``: the mean by a QP (OSQP), the "
        "covariance by an NLP in Cholesky factors (IPOPT) or its certified dual. Non-convergence is "
        "reported in ``status``.",
        CovarianceSteeringRequest,
        CovarianceSteeringResponse,
        covariance_steering_json,
        COVARIANCE_STEERING,
        covariance_steering_cost,
    )
)
