"""Work done inside a worker process: from a validated request to a serialised response.

Rasterising densities and writing large frames are as much work as a small solve, so they
run here too, not on the event loop; the JSON is produced here and passed through.
"""

from __future__ import annotations

from dataclasses import asdict

import numpy as np

from models.problems import GeodesicRequest
from ocp import geodesic
from ocp.errors import SolverFailure

from .schemas import GeodesicResponse
from .worker import report_progress


def geodesic_json(body: GeodesicRequest, time_limit: float) -> bytes:
    problem = body.to_ocp()
    result = geodesic.solve(
        problem,
        body.method.value,
        progress=lambda p: report_progress(asdict(p)),
        tolerance=body.tolerance,
        max_iterations=body.max_iterations,
        time_limit=time_limit,
    )
    response = GeodesicResponse.of(result, body.resolved_grid(), body.frames)
    if not _finite(response):
        raise SolverFailure(
            f"the {body.method.value} solver ended ({result.status}) with non-finite values; "
            "check the scales of the grid and the densities"
        )
    return response.model_dump_json().encode()


def _finite(response: GeodesicResponse) -> bool:
    if not np.isfinite(response.squared_distance):
        return False
    return all(np.all(np.isfinite(f.density)) and np.all(np.isfinite(f.velocity)) for f in response.frames)
