"""Model refinement endpoints (Problem 1.3): refine an output map by the Brenier map, and evaluate
output maps — their costs, solve functions, examples and registry entries.
"""

from __future__ import annotations

import numpy as np

from models.refinement import (
    OutputsRequest,
    OutputsResponse,
    RefineRequest,
    RefineResponse,
)
from ocp.errors import DomainError
from ocp.modelling.refinement import EXACT_POINTS, refine, refine_entropic, refine_on_grid
from service.endpoints.common import (
    _I2,
    BASE_COST,
    _cells,
    _entropic_cost,
    _geodesic_cost,
    _grid_map,
    _lp_cost,
    _map_cost,
    _points,
    entropic_solve,
    finite,
)
from service.endpoints.registry import Endpoint, Example, register


def refine_cost(body: RefineRequest) -> float:
    if body.is_entropic():
        n, m = _points(body.prediction), _points(body.measurement)
        exact = _lp_cost(min(n, EXACT_POINTS), min(m, EXACT_POINTS))  # distance_before and _after
        return _entropic_cost(body) + 2 * exact
    if body.on_grid():  # and a static solve for the distance after
        return _map_cost(body) + _geodesic_cost("static", _cells(body.resolved_grid()), 0, 1)
    return BASE_COST + _lp_cost(_points(body.prediction), _points(body.measurement))


def outputs_cost(body: OutputsRequest) -> float:
    return BASE_COST + 2e-6 * len(body.states)


def refine_json(body: RefineRequest, time_limit: float) -> bytes:
    output_map = None if body.output_map is None else body.output_map.to_ocp()
    if body.is_entropic():
        result, seconds = entropic_solve(body, time_limit)
        refined = refine_entropic(*body.entropic_pair(), result, output_map, body.steps)
        return RefineResponse.of_entropic(finite(refined), body.output_map, seconds).model_dump_json().encode()
    if body.on_grid():
        problem, grid_map = _grid_map(body, time_limit)
        result = refine_on_grid(problem, grid_map, output_map, body.steps)
        return RefineResponse.of(result, body.output_map, body.resolved_grid()).model_dump_json().encode()
    result = finite(refine(body.prediction.to_ocp(), body.measurement.to_ocp(), output_map, body.steps))
    return RefineResponse.of(result, body.output_map).model_dump_json().encode()


def outputs_json(body: OutputsRequest, time_limit: float) -> bytes:
    values = body.output_map.to_ocp()(np.asarray(body.states, float))
    if not np.all(np.isfinite(values)):
        bad = int(np.argmax(~np.all(np.isfinite(values), axis=1)))
        raise DomainError(
            f"the output map is not finite at states[{bad}] (a division by zero, log of a negative number?)",
            ("states", bad),
        )
    return OutputsResponse(outputs=values.tolist()).model_dump_json().encode()


REFINE = {
    "paper_section_v_j1": Example(
        summary="The paper's Section V example at j = 1",
        value={
            "prediction": {"kind": "gaussian", "mean": [-1.9, -0.4], "cov": [[2.15, 1.17], [1.17, 4.13]]},
            "measurement": {"kind": "gaussian", "mean": [0.014, 3.02], "cov": [[0.772, -4.6988], [-4.6988, 33.974]]},
            "output_map": {"C": _I2},
            "steps": [0.0, 0.5, 1.0],
        },
    ),
    "expression_on_grid": Example(
        summary="A nonlinear output map refined by the exact LP on a 12² grid",
        value={
            "prediction": {"kind": "gaussian", "mean": [0.0, 0.0], "cov": [[0.2, 0.0], [0.0, 0.2]]},
            "measurement": {"kind": "gaussian", "mean": [0.3, 0.1], "cov": [[0.25, 0.05], [0.05, 0.15]]},
            "output_map": {"kind": "expression", "states": ["x1", "x2"], "outputs": ["x1 + 0.3*x2**2", "x2"]},
            "method": "lp",
            "grid": {"lower": [-2.0, -2.0], "upper": [2.0, 2.0], "shape": [12, 12]},
            "steps": [0.0, 1.0],
        },
    ),
}

OUTPUTS = {
    "expression": Example(
        summary="An expression output map at two states",
        value={
            "output_map": {"kind": "expression", "states": ["x1", "x2"], "outputs": ["x1 + 0.3*x2**2", "x2"]},
            "states": [[0.0, 1.0], [1.0, -1.0]],
        },
    ),
    "composed": Example(
        summary="A composed map y = β(h(x)) with a 2-cell grid correction",
        value={
            "output_map": {
                "kind": "composed",
                "output": {"C": [[1.0]]},
                "correction": {
                    "kind": "grid",
                    "grid": {"lower": [0.0], "upper": [1.0], "shape": [2]},
                    "images": [[0.3, 0.9]],
                },
            },
            "states": [[0.25], [0.5], [2.0]],
        },
    ),
}


# -- the entries ------------------------------------------------------------------------------

register(
    Endpoint(
        "refine",
        "/v1/models/refine",
        "models",
        "Refine a model's output map by the Brenier map (Problem 1.3)",
        "The Brenier map β from the predicted to the measured output PDF, the refined output map β∘h "
        "and the synthetic-time path between them. Two Gaussians with a linear output map: β affine and "
        "β∘h linear (the paper's Section V). Otherwise β is computed on a grid by ``method`` (lp, static, "
        "monge_ampere) and β∘h is a composed map, evaluable by /v1/models/outputs.",
        RefineRequest,
        RefineResponse,
        refine_json,
        REFINE,
        refine_cost,
    )
)

register(
    Endpoint(
        "outputs",
        "/v1/models/outputs",
        "models",
        "Evaluate an output map at states",
        "y = h(x) at every state for a linear, expression or composed output map (the refined output map "
        "/v1/models/refine returns, sent back as it is).",
        OutputsRequest,
        OutputsResponse,
        outputs_json,
        OUTPUTS,
        outputs_cost,
    )
)
