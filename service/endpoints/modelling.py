"""Data-driven modelling endpoints (Problem 1.2): propagate a density through a system, identify
per-horizon models from observed densities, and simulate them — their costs, solve functions,
examples and registry entries.
"""

from __future__ import annotations

from functools import cache
from typing import Any

import numpy as np

from models.modelling import (
    AnyModel,
    Coupling,
    IdentifyHorizon,
    IdentifyRequest,
    IdentifyResponse,
    PropagateRequest,
    PropagateResponse,
    SampleModel,
    SimulatedPoints,
    SimulateRequest,
    SimulateResponse,
)
from models.snapshots import SampleIdentifyHorizon, SampleIdentifyResponse
from ocp.errors import DomainError, SolverFailure
from ocp.modelling import liouville
from service.endpoints.common import (
    BASE_COST,
    _cells,
    _extensions_factor,
    _geodesic_cost,
    entropic_seconds,
    finite,
    report_progress,
)
from service.endpoints.registry import Endpoint, Example, Inputs, Split, register
from service.endpoints.transport import (
    _solve_geodesic,
)


def identify_cost(body: IdentifyRequest) -> float:
    """Of one horizon: the horizons run in parallel, each its own task (on samples, the largest)."""
    if body.on_samples:
        return max(_snapshot_horizon_cost(body, j) for j in range(body.horizons))
    return _extensions_factor(body) * _geodesic_cost(
        body.method, _cells(body.grid), body.time_steps, body.frames_per_horizon, body.tolerance, body.max_iterations
    )


def _snapshot_horizon_cost(body: IdentifyRequest, j: int) -> float:
    """The exact LP ≈ 1.2e-7 s per pair of points (2000² in 2-D: 0.5 s) and its field's Sinkhorn
    solve ≈ 100 iterations; the entropic map as :func:`entropic_seconds` says."""
    a, b = body.horizon_snapshots(j)
    n, m, d = len(a.points), len(b.points), a.dim
    if _coupling(body, n, m) is Coupling.lp:
        return BASE_COST + 1.2e-7 * n * m + 100 * n * m * (2 * d + 3) * 1e-10
    return BASE_COST + entropic_seconds(n, m, d, body.epsilon == "auto")


def _coupling(body: IdentifyRequest, n: int, m: int) -> Coupling:
    from ocp.modelling.snapshots import resolve_coupling

    return Coupling(resolve_coupling(body.coupling.value, n, m))


def propagate_cost(body: PropagateRequest) -> float:
    """DOP853 at rtol 1e-10: ≈ 3e-5 s per sample and output time in 2-D (500 Duffing samples, 10 times: 0.16 s)."""
    samples = body.count if body.count is not None else len(getattr(body.initial, "points", ()) or ())
    return 0.005 + 1.5e-5 * max(samples, 1) * len(body.times) * body.system.dim


def simulate_cost(body: SimulateRequest) -> float:
    """On a grid, classical RK4 on the multilinear field, vectorised over points: ≈ 2e-5 s per
    point and output time, more with many frames (a ``model_job``'s frames are unknown here). On
    samples, one evaluation of each horizon's map at the points (as an entropic map's iteration,
    :func:`entropic_seconds`), a preimage (≈ 10 more) when t0 is inside a horizon."""
    points = len(body.points) if body.points is not None else (body.count or 1)
    model = body.model
    if isinstance(model, SampleModel):
        d = model.dim
        pairs = sum(len(h.map.points) for h in model.horizons) * (points + len(body.queries) * 10)
        return 0.005 + 2 * pairs * (2 * d + 3) * 1e-10
    frames = 0 if model is None else sum(len(h.frames) for h in model.horizons)
    return 0.005 + 2e-5 * points * (len(body.times) + frames)


# -- split and inputs --------------------------------------------------------------------------


def identify_parts(body: IdentifyRequest) -> list[IdentifyRequest]:
    return [body.horizon(j) for j in range(body.horizons)]


def identify_frame(body: IdentifyRequest) -> tuple[bytes, bytes, bytes]:
    if body.grid is None:
        return b'{"horizons":[', b",", b"]}"
    return b'{"grid":' + body.grid.model_dump_json().encode() + b',"horizons":[', b",", b"]}"


def simulate_model_job(body: SimulateRequest) -> str | None:
    return body.model_job


async def fetch_identify_result(job_id: str | None, store: Any) -> tuple:
    """The stored result of the identify job ``model_job`` names; ``None`` for a request
    carrying its model."""

    if job_id is None:
        return (None,)
    rec = await store.get(job_id)
    if rec is None or rec.kind != "identify":
        raise DomainError(f"no identify job {job_id} (unknown, expired, or of another kind)", ("model_job",))
    if rec.state != "succeeded":
        raise DomainError(
            f"identify job {job_id} is {rec.state}: it has no model to simulate"
            + (" yet" if rec.state in ("queued", "running") else ""),
            ("model_job",),
        )
    return (await store.result(job_id),)


def identify_horizon_json(body: IdentifyRequest, time_limit: float) -> bytes:
    """An identify request of one horizon (a part, :meth:`~models.IdentifyRequest.horizon`):
    the geodesic η_0 → η_1 in physical time, or on samples the map between the two snapshots."""
    if body.on_samples:
        return _snapshot_horizon_json(body, time_limit)
    # proximal starts from the static geodesic where it can (plain W₂): the identification's
    # horizons move mass by about a cell, where the coarse-to-fine start creeps for thousands of
    # iterations (see ocp.geodesic.proximal._static_start)
    result = _solve_geodesic(body.horizon_problem(0), body, time_limit, start="static")
    start, end = body.observations[0].time, body.observations[1].time
    return IdentifyHorizon.of(result, start, end, body.frames_per_horizon).model_dump_json().encode()


def _snapshot_horizon_json(body: IdentifyRequest, time_limit: float) -> bytes:
    import time

    from ocp.modelling.snapshots import couple

    started = time.perf_counter()
    source, target = body.horizon_snapshots(0)
    start, end = body.observations[0].time, body.observations[1].time
    horizon = couple(
        source,
        target,
        start,
        end,
        _coupling(body, len(source.points), len(target.points)).value,
        body.resolved_epsilon(),
        body.frames_per_horizon,
        time_limit=time_limit,
        progress=report_progress,
    )
    # a solve stopped by the time limit is answered, its report saying so (sinkhorn.converged)
    return SampleIdentifyHorizon.of(horizon, time.perf_counter() - started).model_dump_json().encode()


@cache
def _model_adapter():
    from pydantic import TypeAdapter

    return TypeAdapter(AnyModel)


def _parse_model(model_json: bytes):
    """A stored identify result as the model simulate takes (on a grid or on samples)."""
    return _model_adapter().validate_json(model_json)


def simulate_json(body: SimulateRequest, model_json: bytes | None, time_limit: float) -> bytes:
    """``model_json``: the stored result of the identify job ``body.model_job`` names."""
    if model_json is not None:
        from pydantic import ValidationError

        try:
            model = _parse_model(model_json)
        except ValidationError as exc:  # the limits changed since the job ran, say
            raise SolverFailure(f"the model of job {body.model_job} no longer validates: {exc}") from None
        body = body.with_model(model)
    assert body.model is not None  # given, or resolved from model_job above
    field = body.model.to_ocp()
    t0 = field.span[0] if body.t0 is None else body.t0
    paths = finite(field.integrate(body.start_points(), t0, body.times, time_limit=time_limit))
    velocities: list = [None] * len(body.queries)
    for t in dict.fromkeys(q.time for q in body.queries):  # the queries of one time at once
        index = [i for i, q in enumerate(body.queries) if q.time == t]
        v = finite(field.velocity(np.asarray([body.queries[i].point for i in index], float), t))
        for i, row in zip(index, v, strict=True):
            velocities[i] = row.tolist()
    return (
        SimulateResponse(
            times=[SimulatedPoints(time=t, points=p.tolist()) for t, p in zip(body.times, paths, strict=True)],
            velocities=velocities,
        )
        .model_dump_json()
        .encode()
    )


def propagate_json(body: PropagateRequest, time_limit: float) -> bytes:
    points, log_pdf = body.initial_samples()
    snapshots = finite(
        liouville.propagate(body.system.to_ocp(), points, log_pdf, body.t0, body.times, time_limit=time_limit)
    )
    return PropagateResponse.of(snapshots).model_dump_json().encode()


DUFFING = {
    "kind": "ode",
    "states": ["x1", "x2"],
    "parameters": {"alpha": 1.0, "beta": -1.0, "delta": 0.5},
    "rhs": ["x2", "-alpha*x1**3 - beta*x1 - delta*x2"],
}

PROPAGATE = {
    "duffing": Example(
        summary="The paper's Duffing data: 500 samples of U([−2, 2]²) at t = 0.5, 1, …, 5",
        value={
            "system": DUFFING,
            "initial": {"kind": "uniform", "lower": [-2.0, -2.0], "upper": [2.0, 2.0]},
            "count": 500,
            "seed": 0,
            "times": [0.5 * j for j in range(1, 11)],
        },
    ),
    "linear_gaussian": Example(
        summary="A Gaussian through a linear system",
        value={
            "system": {"kind": "linear", "A": [[0.0, 1.0], [-1.0, -0.2]]},
            "initial": {"kind": "gaussian", "mean": [1.0, 0.0], "cov": [[0.1, 0.0], [0.0, 0.1]]},
            "count": 100,
            "times": [0.5, 1.0],
        },
    ),
}

_G = {"lower": [-2.0, -2.0], "upper": [2.0, 2.0], "shape": [16, 16]}

IDENTIFY = {
    "gaussians": Example(
        summary="Three Gaussian observations at unequal times on a 16×16 grid",
        value={
            "observations": [
                {"time": 0.0, "density": {"kind": "gaussian", "mean": [-0.8, 0.0], "cov": [[0.15, 0.0], [0.0, 0.15]]}},
                {"time": 0.5, "density": {"kind": "gaussian", "mean": [0.0, 0.5], "cov": [[0.2, 0.0], [0.0, 0.1]]}},
                {"time": 1.5, "density": {"kind": "gaussian", "mean": [0.8, 0.0], "cov": [[0.1, 0.0], [0.0, 0.2]]}},
            ],
            "grid": _G,
            "time_steps": 8,
            "frames_per_horizon": 3,
        },
    ),
}


def _snapshot(seed: int, shift: float, stretch: float, n: int = 30) -> list[list[float]]:
    """n points in 3-D, a fixed draw (rounded to 2 decimals: the example is literal JSON)."""
    r = np.random.default_rng(seed)
    points = r.standard_normal((n, 3)) * [stretch, 1.0, 0.5] + [shift, 0.0, 0.0]
    return np.round(points, 2).tolist()


IDENTIFY["snapshots"] = Example(
    summary="Three snapshots of 30 points in 3-D, no grid: the exact LP per horizon (coupling auto)",
    value={
        "observations": [
            {"time": t, "density": {"kind": "samples", "points": _snapshot(j, shift, stretch)}}
            for j, (t, shift, stretch) in enumerate([(0.0, -1.0, 0.6), (0.4, 0.0, 1.0), (1.0, 1.0, 1.5)])
        ],
        "frames_per_horizon": 3,
    },
)

SIMULATE = {
    "constant_field": Example(
        summary="Two points through a one-horizon model with a constant field",
        value={
            "model": {
                "grid": {"lower": [0.0], "upper": [1.0], "shape": [4]},
                "horizons": [
                    {
                        "start": 0.0,
                        "end": 1.0,
                        "frames": [
                            {"time": 0.0, "velocity": [[0.2, 0.2, 0.2, 0.2]]},
                            {"time": 1.0, "velocity": [[0.2, 0.2, 0.2, 0.2]]},
                        ],
                    }
                ],
            },
            "points": [[0.2], [0.5]],
            "times": [0.5, 1.0],
            "queries": [{"time": 0.25, "point": [0.4]}],
        },
    ),
}


# -- the entries ------------------------------------------------------------------------------

register(
    Endpoint(
        "propagate",
        "/v1/models/propagate",
        "models",
        "Propagate a density through a system (Liouville, exact PDF values)",
        "Samples of the initial density and their PDF values carried along the characteristics of "
        "ẋ = f(x, t): d log ξ/dt = −∇·f (the divergence from CasADi's Jacobian), integrated by DOP853 "
        "(relative tolerance 1e-10); the outputs y = h(x, t) at every requested time.",
        PropagateRequest,
        PropagateResponse,
        propagate_json,
        PROPAGATE,
        propagate_cost,
    )
)

register(
    Endpoint(
        "identify",
        "/v1/models/identify",
        "models",
        "Per-horizon Benamou–Brenier models from observed densities (Problem 1.2)",
        "For each horizon [t_j, t_{j+1}] the geodesic between the gridded η_j and η_{j+1}: its frames "
        "at t_j + s Δt_j with the velocity in physical time (v / Δt_j) and W₂². The horizons are "
        "independent and solved in parallel by the worker processes.",
        IdentifyRequest,
        IdentifyResponse,
        identify_horizon_json,
        IDENTIFY,
        identify_cost,
        split=Split(identify_parts, identify_frame),
        alternatives=(SampleIdentifyResponse,),
    )
)

register(
    Endpoint(
        "simulate",
        "/v1/models/simulate",
        "models",
        "Push points through an identified model",
        "Trajectories of the points under the identified piecewise-in-time field (multilinear in x, "
        "linear in t between frames; classical Runge–Kutta), at each requested time; and v at each "
        "query (time, point).",
        SimulateRequest,
        SimulateResponse,
        simulate_json,
        SIMULATE,
        simulate_cost,
        inputs=Inputs(simulate_model_job, fetch_identify_result),
    )
)
