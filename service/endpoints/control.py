"""Control endpoints (Problem 1.1): density feedback, covariance steering and density steering —
their costs, solve functions, examples and registry entries.
"""

from __future__ import annotations

import time
from typing import Any

from models.control import (
    CovarianceSteeringRequest,
    CovarianceSteeringResponse,
    DensityFeedbackRequest,
    DensityFeedbackResponse,
    DensitySteeringRequest,
    DensitySteeringResponse,
    FeedbackHorizonResult,
    SteeringMethod,
    TerminalCondition,
)
from ocp.control.covariance_steering import steer
from ocp.control.density_steering import MAX_PAIRS, steer_gaussian, steer_gaussian_bridge, steer_grid, steer_samples
from ocp.control.density_steering.feedback import grid_feedback_map, samples_feedback
from ocp.control.feedback import density_feedback
from ocp.core.grid import GridDensity
from ocp.errors import DomainError
from ocp.transport.discrete import Empirical
from ocp.transport.gaussian import Gaussian
from service.endpoints.common import _I2, BASE_COST, _lp_cost, _points, finite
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


def density_steering_cost(body: DensitySteeringRequest) -> float:
    """The reach (N small products of d×d matrices; continuous: N + 1 matrix exponentials), the
    coupling (closed form; POT's LP; Sinkhorn ≈ 1e-6 s per pair of cells with mass; the static
    engine on twice the finer grid's cells ≈ 4e-5 s per cell) and a grid policy's feedback
    (≈ 1e-7 s per pair and step)."""
    d = body.initial.dim
    reach = body.steps * d**3 * (2e-7 if body.dynamics.value == "continuous" else 2e-8)
    if body.initial.kind != "grid":
        return BASE_COST + reach + _lp_cost(_points(body.initial), _points(body.target))
    n0, n1 = body.cells_with_mass()
    method = body.resolved_method().value
    if method == "lp":
        coupling, pairs = _lp_cost(n0, n1), n0 + n1
    elif method == "sinkhorn":
        coupling, pairs = 1e-6 * n0 * n1, min(n0 * n1, MAX_PAIRS)
    else:
        coupling, pairs = 4e-5 * 2 * max(_points(body.initial), _points(body.target)), min(9 * n0, MAX_PAIRS)
    return BASE_COST + reach + coupling + 1e-7 * pairs * body.steps


def density_steering_json(body: DensitySteeringRequest, time_limit: float) -> bytes:
    reach = body.reach()
    initial, target = body.initial.to_ocp(), body.target.to_ocp()  # of one kind (the request says)
    noise = body.noise or 0.0
    if isinstance(initial, Gaussian) and isinstance(target, Gaussian):
        result = (
            steer_gaussian_bridge(reach, initial, target, noise) if noise else steer_gaussian(reach, initial, target)
        )
    elif isinstance(initial, Empirical) and isinstance(target, Empirical):
        result = steer_samples(reach, initial, target)
    elif isinstance(initial, GridDensity) and isinstance(target, GridDensity):
        grid = None if body.grid is None else body.grid.to_ocp()
        options = {"time_limit": time_limit}
        result = steer_grid(reach, initial, target, body.resolved_method().value, noise, options, grid)
    else:  # refused by the request's validation
        raise DomainError(f"density steering does not serve {body.initial.kind} densities")
    return DensitySteeringResponse.of(finite(result), body.evaluate).model_dump_json().encode()


def density_feedback_json(body: DensityFeedbackRequest, time_limit: float) -> bytes:
    systems = [s.to_ocp() for s in body.systems]
    targets: list[Any] = [t.to_ocp() for t in body.targets]  # of one kind (the request says)
    objective: Any = body.objective.value
    kind = body.kind_of(body.targets[0])
    horizons: list[Any]
    if kind == "gaussian":
        horizons = density_feedback(systems, targets, objective)
    else:
        deadline = time.perf_counter() + time_limit
        horizons = []
        for j in range(len(targets) - 1):
            system = systems[j if len(systems) > 1 else 0]
            if kind == "samples":
                horizons.append(samples_feedback(j, system, targets[j], targets[j + 1], objective))
            else:
                options = (
                    {"time_limit": max(deadline - time.perf_counter(), 1.0)} if body.grid_method() == "static" else {}
                )
                horizons.append(
                    grid_feedback_map(j, system, targets[j], targets[j + 1], objective, body.grid_method(), options)
                )
    return (
        DensityFeedbackResponse(horizons=[FeedbackHorizonResult.of(h) for h in finite(horizons)])
        .model_dump_json()
        .encode()
    )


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

DENSITY_STEERING = {
    "gaussians": Example(
        summary="A double integrator carries one Gaussian onto another in 20 steps",
        value={
            "system": {"A": [[1.0, 0.1], [0.0, 1.0]], "B": [[0.005], [0.1]]},
            "steps": 20,
            "initial": {"kind": "gaussian", "mean": [1.0, 0.0], "cov": _I2},
            "target": {"kind": "gaussian", "mean": [0.0, 0.0], "cov": [[0.1, 0.0], [0.0, 0.1]]},
        },
    ),
    "samples": Example(
        summary="Samples onto samples in continuous time, with the controls at two states",
        value={
            "system": {"A": [[0.0, 1.0], [-1.0, 0.0]], "B": [[0.0], [1.0]]},
            "steps": 10,
            "dynamics": "continuous",
            "horizon": 1.0,
            "initial": {"kind": "samples", "points": [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]},
            "target": {"kind": "samples", "points": [[2.0, 0.0], [2.0, 1.0], [3.0, 0.0]]},
            "evaluate": [{"step": 0, "states": [[0.0, 0.0], [0.5, 0.5]]}],
        },
    ),
    "grids": Example(
        summary="A 1-D density splits in two under a feedback on a grid (the exact LP on the cell masses)",
        value={
            "system": {"A": [[1.0]], "B": [[0.1]]},
            "steps": 10,
            "initial": {
                "kind": "grid",
                "grid": {"lower": [-1.0], "upper": [1.0], "shape": [8]},
                "values": [0.0, 0.5, 1.0, 2.0, 2.0, 1.0, 0.5, 0.0],
            },
            "target": {
                "kind": "grid",
                "grid": {"lower": [-1.0], "upper": [1.0], "shape": [8]},
                "values": [1.0, 2.0, 1.0, 0.0, 0.0, 1.0, 2.0, 1.0],
            },
        },
    ),
    "bridge": Example(
        summary="The Schrödinger bridge between Gaussians through a double integrator with noise",
        value={
            "system": {"A": [[0.0, 1.0], [0.0, 0.0]], "B": [[0.0], [1.0]]},
            "steps": 10,
            "dynamics": "continuous",
            "horizon": 1.0,
            "noise": 0.2,
            "initial": {"kind": "gaussian", "mean": [1.0, 0.0], "cov": _I2},
            "target": {"kind": "gaussian", "mean": [0.0, 0.5], "cov": [[0.2, 0.0], [0.0, 0.3]]},
        },
    ),
}


# -- the entries ------------------------------------------------------------------------------

register(
    Endpoint(
        "density_feedback",
        "/v1/control/density-feedback",
        "control",
        "Feedback realising the Brenier map (Problem 1.1)",
        "Per horizon j, ``u_j = K_j x_j + κ_j`` with ``A_j + B_j K_j = G`` and ``B_j κ_j = g`` for the "
        "map (G, g) the objective calls for; existence, uniqueness and the residual reported. Samples or "
        "grid targets: the feedback u_j(x) = B_j⁺ (T_j(x) − A_j x) of the Brenier map T_j as a policy.",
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

register(
    Endpoint(
        "density_steering",
        "/v1/control/density-steering",
        "control",
        "Steer any density onto another through a linear system (optimal transport over it)",
        "The least expected energy E Σ u_kᵀ R u_k (or E ∫ uᵀ R u dt) that carries ``initial`` onto "
        "``target`` through ``x⁺ = A_k x + B_k u`` (or ``ẋ = Ax + Bu``): optimal transport with the cost "
        "(x_N − Φx_0)ᵀ G⁻¹ (x_N − Φx_0) of the least-energy transfer (G the reachability Gramian), "
        "solved in reduced coordinates by the Bures formula (Gaussians: an affine feedback), the "
        "exact LP (samples: each sample's path and inputs) or, for grids, the LP on the cell masses or "
        "the static engine (a feedback on a grid). With noise in continuous time, the Schrödinger "
        "bridge (Gaussians: closed form; grids: Sinkhorn). Chen, Georgiou & Pavon, IEEE TAC 62(5), 2017.",
        DensitySteeringRequest,
        DensitySteeringResponse,
        density_steering_json,
        DENSITY_STEERING,
        density_steering_cost,
    )
)
