"""The solve function of every endpoint, run inside a worker process: validated request → JSON.

Each takes ``(body, …, time_limit)`` and returns the response's JSON bytes: writing the
response (large frames, say) is as much work as a small solve, so it runs here too, never on
the event loop, which passes bytes through. The registry (:mod:`service.endpoints`) names them.
"""

from __future__ import annotations

from dataclasses import asdict

import numpy as np

from models import problems
from ocp import distances, geodesic, liouville, maps
from ocp.covariance_steering import steer
from ocp.errors import DomainError, SolverFailure
from ocp.feedback import density_feedback
from ocp.refinement import refine, refine_on_grid

from .calls import finite
from .schemas import (
    BrenierMapResponse,
    CovarianceSteeringResponse,
    DensityFeedbackResponse,
    FeedbackHorizonResult,
    GeodesicResponse,
    IdentifyHorizon,
    OutputsResponse,
    PropagateResponse,
    RefineResponse,
    SimulatedPoints,
    SimulateResponse,
    WassersteinResponse,
)
from .worker import report_progress


def wasserstein_json(body: problems.WassersteinRequest, time_limit: float) -> bytes:
    result = finite(distances.wasserstein(body.source.to_ocp(), body.target.to_ocp()))
    return WassersteinResponse.of(result).model_dump_json().encode()


def _solve(solve, problem, body, time_limit: float, **options):
    """``solve(problem, method, progress=…, **options)`` with the request's method and options,
    reporting progress; the result is refused if the solver ended with non-finite numbers."""
    method = body.method.value
    result = solve(
        problem,
        method,
        progress=lambda p: report_progress(asdict(p)),
        tolerance=body.tolerance,
        max_iterations=body.max_iterations,
        time_limit=time_limit,
        **options,
    )
    if not (np.isfinite(result.squared_distance) and all(np.all(np.isfinite(a)) for a in result.arrays)):
        raise SolverFailure(
            f"the {method} solver ended ({result.status}) with non-finite values; "
            "check the scales of the grid and the densities"
        )
    return result


def _grid_map(body, time_limit: float):
    """The request's pair on its grid and the Brenier map between them by its grid method."""
    problem = body.grid_problem()
    return problem, _solve(maps.solve, problem, body, time_limit)


def brenier_map_json(body: problems.BrenierMapRequest, time_limit: float) -> bytes:
    if body.on_grid():
        _, result = _grid_map(body, time_limit)
        response = BrenierMapResponse.of_grid(result, body.resolved_grid(), body.steps, body.evaluate)
        return response.model_dump_json().encode()
    result = finite(distances.brenier(body.source.to_ocp(), body.target.to_ocp(), body.steps))
    return BrenierMapResponse.of(result, body.evaluate).model_dump_json().encode()


def density_feedback_json(body: problems.DensityFeedbackRequest, time_limit: float) -> bytes:
    horizons = finite(
        density_feedback([s.to_ocp() for s in body.systems], [t.to_ocp() for t in body.targets], body.objective.value)
    )
    return DensityFeedbackResponse(horizons=[FeedbackHorizonResult.of(h) for h in horizons]).model_dump_json().encode()


def refine_json(body: problems.RefineRequest, time_limit: float) -> bytes:
    output_map = None if body.output_map is None else body.output_map.to_ocp()
    if body.on_grid():
        problem, grid_map = _grid_map(body, time_limit)
        result = refine_on_grid(problem, grid_map, output_map, body.steps)
        return RefineResponse.of(result, body.output_map, body.resolved_grid()).model_dump_json().encode()
    result = finite(refine(body.prediction.to_ocp(), body.measurement.to_ocp(), output_map, body.steps))
    return RefineResponse.of(result, body.output_map).model_dump_json().encode()


def outputs_json(body: problems.OutputsRequest, time_limit: float) -> bytes:
    values = body.output_map.to_ocp()(np.asarray(body.states, float))
    if not np.all(np.isfinite(values)):
        bad = int(np.argmax(~np.all(np.isfinite(values), axis=1)))
        raise DomainError(
            f"the output map is not finite at states[{bad}] (a division by zero, log of a negative number?)",
            ("states", bad),
        )
    return OutputsResponse(outputs=values.tolist()).model_dump_json().encode()


def covariance_steering_json(body: problems.CovarianceSteeringRequest, time_limit: float) -> bytes:
    problem = body.to_ocp()
    result = finite(steer(problem, time_limit, body.method.value))
    return CovarianceSteeringResponse.of(result, problem.chance_constraints).model_dump_json().encode()


def _solve_geodesic(problem, body, time_limit: float, **options):
    """The geodesic (or, for ``static``, the Brenier map it interpolates; its frames are
    interpolations of finite arrays)."""
    return _solve(geodesic.solve, problem, body, time_limit, **options)


def geodesic_json(body: problems.GeodesicRequest, time_limit: float) -> bytes:
    result = _solve_geodesic(body.to_ocp(), body, time_limit)
    return GeodesicResponse.of(result, body.resolved_grid(), body.frames).model_dump_json().encode()


def identify_horizon_json(body: problems.IdentifyRequest, time_limit: float) -> bytes:
    """An identify request of one horizon (a part, :meth:`~models.problems.IdentifyRequest.horizon`):
    the geodesic η_0 → η_1 in physical time."""
    # proximal starts from the static geodesic where it can (plain W₂): the identification's
    # horizons move mass by about a cell, where the coarse-to-fine start creeps for thousands of
    # iterations (see ocp.geodesic.proximal._static_start)
    result = _solve_geodesic(body.horizon_problem(0), body, time_limit, start="static")
    start, end = body.observations[0].time, body.observations[1].time
    return IdentifyHorizon.of(result, start, end, body.frames_per_horizon).model_dump_json().encode()


def simulate_json(body: problems.SimulateRequest, model_json: bytes | None, time_limit: float) -> bytes:
    """``model_json``: the stored result of the identify job ``body.model_job`` names."""
    if model_json is not None:
        from pydantic import ValidationError

        try:
            model = problems.IdentifiedModel.model_validate_json(model_json)
        except ValidationError as exc:  # the limits changed since the job ran, say
            raise SolverFailure(f"the model of job {body.model_job} no longer validates: {exc}") from None
        body = body.with_model(model)
    assert body.model is not None  # given, or resolved from model_job above
    field = body.model.to_ocp()
    t0 = field.span[0] if body.t0 is None else body.t0
    paths = finite(field.integrate(body.start_points(), t0, body.times, time_limit=time_limit))
    velocities = [finite(field.velocity(np.asarray([q.point], float), q.time)[0]).tolist() for q in body.queries]
    return (
        SimulateResponse(
            times=[SimulatedPoints(time=t, points=p.tolist()) for t, p in zip(body.times, paths, strict=True)],
            velocities=velocities,
        )
        .model_dump_json()
        .encode()
    )


def propagate_json(body: problems.PropagateRequest, time_limit: float) -> bytes:
    points, log_pdf = body.initial_samples()
    snapshots = finite(
        liouville.propagate(body.system.to_ocp(), points, log_pdf, body.t0, body.times, time_limit=time_limit)
    )
    return PropagateResponse.of(snapshots).model_dump_json().encode()
