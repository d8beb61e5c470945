"""Every malformed input gets a 4xx problem+json that says what is wrong; the service keeps serving."""

from __future__ import annotations

import json

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings
from tests.conftest import wait_warm

G2 = {"kind": "gaussian", "mean": [0.0, 0.0], "cov": [[1.0, 0.0], [0.0, 1.0]]}
S2 = {"kind": "samples", "points": [[0.0, 0.0], [1.0, 1.0]]}
GRID1 = {"lower": [0.0], "upper": [1.0], "shape": [3]}


def w(source, target=G2):
    return {"source": source, "target": target}


def fb(**over):
    body = {
        "systems": [{"A": [[1.0, 0.0], [0.0, 1.0]], "B": [[1.0], [0.0]]}],
        "targets": [{"mean": [0.0, 0.0], "cov": [[1.0, 0.0], [0.0, 1.0]]}] * 2,
    }
    body.update(over)
    return body


GRID2 = {"lower": [0.0, 0.0], "upper": [1.0, 1.0], "shape": [4, 4]}
GD2 = {"kind": "grid", "grid": GRID2, "values": [[1.0] * 4] * 4}


def geo(**over):
    body = {
        "source": G2,
        "target": {**G2, "mean": [0.5, 0.5]},
        "grid": {"lower": [-3.0, -3.0], "upper": [3.0, 3.0], "shape": [8, 8]},
        "time_steps": 4,
    }
    body.update(over)
    return body


# (id, path, body (dict or raw str), expected status, words the problem must contain)
CASES = [
    ("cov-wrong-size", "/v1/wasserstein", w({**G2, "cov": [[1.0]]}), 422, ["cov", "mean"]),
    ("cov-ragged", "/v1/wasserstein", w({**G2, "cov": [[1.0, 0.0], [0.0]]}), 422, ["ragged"]),
    ("cov-not-square", "/v1/wasserstein", w({**G2, "cov": [[1.0, 0.0]]}), 422, ["square"]),
    ("cov-non-symmetric", "/v1/wasserstein", w({**G2, "cov": [[1.0, 0.5], [0.0, 1.0]]}), 422, ["symmetric"]),
    ("cov-indefinite", "/v1/wasserstein", w({**G2, "cov": [[1.0, 2.0], [2.0, 1.0]]}), 422, ["positive semidefinite"]),
    ("dims-mismatch", "/v1/wasserstein", w({"kind": "gaussian", "mean": [0.0], "cov": [[1.0]]}), 422, ["dimensional"]),
    (
        "nan-literal",
        "/v1/wasserstein",
        '{"source": {"kind": "gaussian", "mean": [NaN, 0], "cov": [[1,0],[0,1]]}, "target": {"kind": "gaussian", "mean": [0, 0], "cov": [[1,0],[0,1]]}}',
        422,
        ["finite"],
    ),
    (
        "infinity-literal",
        "/v1/wasserstein",
        '{"source": {"kind": "gaussian", "mean": [0, 0], "cov": [[Infinity,0],[0,1]]}, "target": {"kind": "gaussian", "mean": [0, 0], "cov": [[1,0],[0,1]]}}',
        422,
        ["finite"],
    ),
    (
        "overflowing-number",
        "/v1/wasserstein",
        '{"source": {"kind": "gaussian", "mean": [1e400, 0], "cov": [[1,0],[0,1]]}, "target": {"kind": "gaussian", "mean": [0, 0], "cov": [[1,0],[0,1]]}}',
        422,
        ["finite"],
    ),
    ("string-number", "/v1/wasserstein", w({**G2, "mean": ["0", 0.0]}), 422, ["number"]),
    ("bool-number", "/v1/wasserstein", w({**G2, "mean": [True, 0.0]}), 422, ["number"]),
    ("unknown-kind", "/v1/wasserstein", w({"kind": "histogram"}), 422, ["kind"]),
    ("missing-kind", "/v1/wasserstein", w({"mean": [0.0, 0.0]}), 422, ["kind"]),
    ("extra-field", "/v1/wasserstein", w({**G2, "covariance": [[1.0]]}), 422, ["covariance"]),
    ("empty-samples", "/v1/wasserstein", w({"kind": "samples", "points": []}, S2), 422, ["points"]),
    ("empty-point", "/v1/wasserstein", w({"kind": "samples", "points": [[]]}, S2), 422, ["points"]),
    ("ragged-points", "/v1/wasserstein", w({"kind": "samples", "points": [[0.0, 1.0], [1.0]]}, S2), 422, ["row 1"]),
    ("negative-weight", "/v1/wasserstein", w({**S2, "weights": [1.0, -0.5]}, S2), 422, ["greater than or equal to 0"]),
    # each finite, their sum not (math.fsum raises OverflowError on it: was a 500, found by schemathesis)
    ("weights-overflow-sum", "/v1/wasserstein", w({**S2, "weights": [1.6e308, 1.2e308]}, S2), 422, ["infinity"]),
    ("zero-weights", "/v1/wasserstein", w({**S2, "weights": [0.0, 0.0]}, S2), 422, ["all values are zero"]),
    ("weights-length", "/v1/wasserstein", w({**S2, "weights": [1.0]}, S2), 422, ["1 values for 2 points"]),
    ("negative-density", "/v1/wasserstein", w({**S2, "density": [1.0, -1.0]}, S2), 422, ["density"]),
    (
        "grid-upper-below-lower",
        "/v1/wasserstein",
        w(
            {"kind": "grid", "grid": {"lower": [1.0], "upper": [0.0], "shape": [3]}, "values": [1, 1, 1]},
            {"kind": "samples", "points": [[0.0]]},
        ),
        422,
        ["upper must exceed lower"],
    ),
    (
        "grid-axes-disagree",
        "/v1/wasserstein",
        w({"kind": "grid", "grid": {"lower": [0.0, 0.0], "upper": [1.0], "shape": [3]}, "values": [1, 1, 1]}, S2),
        422,
        ["one entry per axis"],
    ),
    (
        "grid-zero-shape",
        "/v1/wasserstein",
        w({"kind": "grid", "grid": {**GRID1, "shape": [0]}, "values": []}, {"kind": "samples", "points": [[0.0]]}),
        422,
        ["shape"],
    ),
    (
        "grid-values-shape",
        "/v1/wasserstein",
        w({"kind": "grid", "grid": GRID1, "values": [1, 1]}, {"kind": "samples", "points": [[0.0]]}),
        422,
        ["grid.shape"],
    ),
    (
        "grid-values-nested-wrong",
        "/v1/wasserstein",
        w({"kind": "grid", "grid": GRID1, "values": [[1], [1], [1]]}, {"kind": "samples", "points": [[0.0]]}),
        422,
        ["must be a number"],
    ),
    (
        "grid-negative",
        "/v1/wasserstein",
        w({"kind": "grid", "grid": GRID1, "values": [1, -1, 1]}, {"kind": "samples", "points": [[0.0]]}),
        422,
        ["≥ 0"],
    ),
    (
        "grid-all-zero",
        "/v1/wasserstein",
        w({"kind": "grid", "grid": GRID1, "values": [0, 0, 0]}, {"kind": "samples", "points": [[0.0]]}),
        422,
        ["all zero"],
    ),
    (
        "grid-nan-string",
        "/v1/wasserstein",
        w({"kind": "grid", "grid": GRID1, "values": [1, "NaN", 1]}, {"kind": "samples", "points": [[0.0]]}),
        422,
        ["must be a number"],
    ),
    ("invalid-json", "/v1/wasserstein", '{"source": ', 422, ["JSON"]),
    ("body-not-object", "/v1/wasserstein", "[1, 2]", 422, ["object"]),
    ("steps-out-of-range", "/v1/brenier-map", {**w(G2), "steps": [0.5, 1.5]}, 422, ["less than or equal to 1"]),
    ("steps-empty", "/v1/brenier-map", {**w(G2), "steps": []}, 422, ["steps"]),
    (
        "no-brenier-map",
        "/v1/brenier-map",
        w({"kind": "gaussian", "mean": [0.0, 0.0], "cov": [[1.0, 0.0], [0.0, 0.0]]}),
        422,
        ["ker"],
    ),
    (
        "feedback-B-rows",
        "/v1/control/density-feedback",
        fb(systems=[{"A": [[1.0, 0.0], [0.0, 1.0]], "B": [[1.0]]}]),
        422,
        ["B has 1 rows"],
    ),
    (
        "feedback-A-not-square",
        "/v1/control/density-feedback",
        fb(systems=[{"A": [[1.0, 0.0]], "B": [[1.0]]}]),
        422,
        ["square"],
    ),
    (
        "feedback-one-target",
        "/v1/control/density-feedback",
        fb(targets=[{"mean": [0.0, 0.0], "cov": [[1.0, 0.0], [0.0, 1.0]]}]),
        422,
        ["targets"],
    ),
    (
        "feedback-systems-count",
        "/v1/control/density-feedback",
        fb(
            systems=[{"A": [[1.0, 0.0], [0.0, 1.0]], "B": [[1.0], [0.0]]}] * 2,
            targets=[{"mean": [0.0, 0.0], "cov": [[1.0, 0.0], [0.0, 1.0]]}] * 4,
        ),
        422,
        ["one per horizon"],
    ),
    (
        "feedback-target-dim",
        "/v1/control/density-feedback",
        fb(targets=[{"mean": [0.0], "cov": [[1.0]]}] * 2),
        422,
        ["state dimension"],
    ),
    ("feedback-objective", "/v1/control/density-feedback", fb(objective="speed"), 422, ["objective"]),
    (
        "refine-C-rows",
        "/v1/models/refine",
        {"prediction": G2, "measurement": G2, "output_map": {"C": [[1.0, 0.0]]}},
        422,
        ["output_map.C"],
    ),
    (
        "refine-offset-length",
        "/v1/models/refine",
        {"prediction": G2, "measurement": G2, "output_map": {"C": [[1.0, 0.0], [0.0, 1.0]], "offset": [1.0]}},
        422,
        ["offset"],
    ),
    (
        "ill-conditioned-covariance",
        "/v1/brenier-map",
        w(
            {"kind": "gaussian", "mean": [0.0, 0.0], "cov": [[1e200, 0.0], [0.0, 1.0]]},
            {"kind": "gaussian", "mean": [0.0, 0.0], "cov": [[1e200, 0.0], [0.0, 1e-200]]},
        ),
        422,
        ["working precision"],
    ),
    (
        "huge-covariance-distance",
        "/v1/wasserstein",
        w(
            {"kind": "gaussian", "mean": [0.0, 0.0], "cov": [[1e300, 0.0], [0.0, 1.0]]},
            {"kind": "gaussian", "mean": [0.0, 0.0], "cov": [[1e300, 0.0], [0.0, 1.0]]},
        ),
        422,
        ["rescale"],
    ),
    (  # a tag that is not a string (found by schemathesis: it crashed the error's explanation)
        "feedback-kind-an-object",
        "/v1/control/density-feedback",
        fb(
            targets=[
                {"grid": {"lower": [0.0], "shape": [4], "upper": [1.0]}, "kind": {}, "values": [0.5, 1.5, 1.5, 0.5]},
                {"cov": [], "mean": [0.0]},
            ]
        ),
        422,
        ["targets.0.kind", "does not go with the kind"],
    ),
    (
        "huge-feedback",
        "/v1/control/density-feedback",
        fb(systems=[{"A": [[1e300, 0.0], [0.0, 1.0]], "B": [[1e300], [0.0]]}]),
        422,
        ["rescale"],
    ),
    ("geodesic-no-grid", "/v1/transport/geodesic", geo(grid=None), 422, ["grid is required"]),
    (
        "geodesic-grids-differ",
        "/v1/transport/geodesic",
        {"source": GD2, "target": {**GD2, "grid": {**GRID2, "upper": [2.0, 1.0]}}},
        422,
        ["grid is required"],
    ),
    ("geodesic-grid-density-off-grid", "/v1/transport/geodesic", geo(source=GD2), 422, ["different grid"]),
    (
        "geodesic-grid-dim",
        "/v1/transport/geodesic",
        geo(grid={"lower": [0.0], "upper": [1.0], "shape": [8]}),
        422,
        ["1-dimensional"],
    ),
    (
        "geodesic-negative-values",
        "/v1/transport/geodesic",
        {"source": {**GD2, "values": [[1.0, -1.0, 1.0, 1.0]] + [[1.0] * 4] * 3}, "target": GD2},
        422,
        ["≥ 0"],
    ),
    (
        "geodesic-zero-mass",
        "/v1/transport/geodesic",
        {"source": {**GD2, "values": [[0.0] * 4] * 4}, "target": GD2},
        422,
        ["all zero"],
    ),
    ("geodesic-time-steps", "/v1/transport/geodesic", geo(time_steps=0), 422, ["time_steps"]),
    ("geodesic-one-time-step", "/v1/transport/geodesic", geo(time_steps=1), 422, ["greater than or equal to 2"]),
    ("geodesic-method", "/v1/transport/geodesic", geo(method="sinkhorn"), 422, ["method"]),
    (
        "geodesic-samples-outside",
        "/v1/transport/geodesic",
        geo(source={"kind": "samples", "points": [[5.0, 5.0], [0.0, 0.0]]}),
        422,
        ["outside the grid"],
    ),
    (
        "geodesic-no-mass-on-grid",
        "/v1/transport/geodesic",
        geo(
            source={"kind": "samples", "points": [[0.0, 0.0], [1.0, 1.0], [0.0, 1.0]], "density": [1.0, 1.0, 1.0]},
            grid={"lower": [2.0, 2.0], "upper": [3.0, 3.0], "shape": [4, 4]},
        ),
        422,
        ["no mass"],
    ),
    (
        "geodesic-collinear-pdf-points",
        "/v1/transport/geodesic",
        geo(source={"kind": "samples", "points": [[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]], "density": [1.0, 1.0, 1.0]}),
        422,
        ["triangulated"],
    ),
    (
        "geodesic-singular-gaussian",
        "/v1/transport/geodesic",
        geo(source={**G2, "cov": [[1.0, 0.0], [0.0, 0.0]]}),
        422,
        ["singular"],
    ),
    (
        "geodesic-4d-grid",
        "/v1/transport/geodesic",
        {
            "source": {
                "kind": "grid",
                "grid": {"lower": [0.0] * 4, "upper": [1.0] * 4, "shape": [2] * 4},
                "values": [[[[1.0] * 2] * 2] * 2] * 2,
            },
            "target": {
                "kind": "grid",
                "grid": {"lower": [0.0] * 4, "upper": [1.0] * 4, "shape": [2] * 4},
                "values": [[[[1.0] * 2] * 2] * 2] * 2,
            },
        },
        422,
        ["1 to 3 axes"],
    ),
    ("geodesic-frames-range", "/v1/transport/geodesic", geo(frames=[0.0, 2.0]), 422, ["frames"]),
    (
        "propagate-unsafe-expression",
        "/v1/models/propagate",
        {
            "system": {"kind": "ode", "states": ["x"], "rhs": ["__import__('os')"]},
            "initial": {"kind": "uniform", "lower": [0.0], "upper": [1.0]},
            "count": 3,
            "times": [1.0],
        },
        422,
        ["unknown function"],
    ),
    (
        "propagate-rhs-count",
        "/v1/models/propagate",
        {
            "system": {"kind": "ode", "states": ["x", "y"], "rhs": ["y"]},
            "initial": {"kind": "uniform", "lower": [0.0, 0.0], "upper": [1.0, 1.0]},
            "count": 3,
            "times": [1.0],
        },
        422,
        ["1 expressions for 2 states"],
    ),
    (
        "propagate-reserved-name",
        "/v1/models/propagate",
        {
            "system": {"kind": "ode", "states": ["t"], "rhs": ["1"]},
            "initial": {"kind": "uniform", "lower": [0.0], "upper": [1.0]},
            "count": 3,
            "times": [1.0],
        },
        422,
        ["reserved"],
    ),
    (
        "propagate-no-count",
        "/v1/models/propagate",
        {
            "system": {"kind": "ode", "states": ["x"], "rhs": ["-x"]},
            "initial": {"kind": "uniform", "lower": [0.0], "upper": [1.0]},
            "times": [1.0],
        },
        422,
        ["count is required"],
    ),
    (
        "propagate-samples-without-pdf",
        "/v1/models/propagate",
        {
            "system": {"kind": "ode", "states": ["x"], "rhs": ["-x"]},
            "initial": {"kind": "samples", "points": [[0.0]]},
            "times": [1.0],
        },
        422,
        ["PDF values"],
    ),
    (
        "propagate-time-before-t0",
        "/v1/models/propagate",
        {
            "system": {"kind": "ode", "states": ["x"], "rhs": ["-x"]},
            "initial": {"kind": "uniform", "lower": [0.0], "upper": [1.0]},
            "count": 3,
            "t0": 1.0,
            "times": [0.5],
        },
        422,
        ["precede"],
    ),
    (
        "propagate-finite-escape",
        "/v1/models/propagate",
        {
            "system": {"kind": "ode", "states": ["x"], "rhs": ["x**2"]},
            "initial": {"kind": "uniform", "lower": [1.0], "upper": [2.0]},
            "count": 3,
            "times": [5.0],
        },
        422,
        ["integrating the characteristics failed"],
    ),
    (
        "identify-times-not-increasing",
        "/v1/models/identify",
        {
            "observations": [{"time": 1.0, "density": G2}, {"time": 1.0, "density": G2}],
            "grid": {"lower": [-3.0, -3.0], "upper": [3.0, 3.0], "shape": [8, 8]},
        },
        422,
        ["increase strictly"],
    ),
    (
        "identify-one-observation",
        "/v1/models/identify",
        {
            "observations": [{"time": 1.0, "density": G2}],
            "grid": {"lower": [-3.0, -3.0], "upper": [3.0, 3.0], "shape": [8, 8]},
        },
        422,
        ["observations"],
    ),
    (
        "identify-interpolate-without-pdf",
        "/v1/models/identify",
        {
            "observations": [{"time": 0.0, "density": S2}, {"time": 1.0, "density": S2}],
            "grid": {"lower": [-3.0, -3.0], "upper": [3.0, 3.0], "shape": [8, 8]},
            "rasterise": "interpolate",
        },
        422,
        ["PDF values"],
    ),
    (
        "simulate-points-and-initial",
        "/v1/models/simulate",
        {
            "model": {
                "grid": GRID1,
                "horizons": [
                    {
                        "start": 0.0,
                        "end": 1.0,
                        "frames": [{"time": 0.0, "velocity": [[0.0] * 3]}, {"time": 1.0, "velocity": [[0.0] * 3]}],
                    }
                ],
            },
            "times": [1.0],
        },
        422,
        ["either points or initial"],
    ),
    (
        "simulate-velocity-shape",
        "/v1/models/simulate",
        {
            "model": {
                "grid": GRID1,
                "horizons": [
                    {
                        "start": 0.0,
                        "end": 1.0,
                        "frames": [{"time": 0.0, "velocity": [[0.0] * 2]}, {"time": 1.0, "velocity": [[0.0] * 3]}],
                    }
                ],
            },
            "points": [[0.5]],
            "times": [1.0],
        },
        422,
        ["shape [1, 3]"],
    ),
    (
        "simulate-time-outside",
        "/v1/models/simulate",
        {
            "model": {
                "grid": GRID1,
                "horizons": [
                    {
                        "start": 0.0,
                        "end": 1.0,
                        "frames": [{"time": 0.0, "velocity": [[0.0] * 3]}, {"time": 1.0, "velocity": [[0.0] * 3]}],
                    }
                ],
            },
            "points": [[0.5]],
            "times": [2.0],
        },
        422,
        ["output times"],
    ),
    (
        "huge-magnitudes",
        "/v1/wasserstein",
        w(
            {"kind": "samples", "points": [[1e200, 0.0], [0.0, 1e200]]},
            {"kind": "samples", "points": [[-1e200, 0.0], [0.0, 1.0]]},
        ),
        422,
        ["rescale"],
    ),
    # the dynamic-only fields (obstacle, potential, unbalanced)
    ("obstacle-shape", "/v1/transport/geodesic", geo(obstacle=[[False] * 8] * 7), 422, ["obstacle", "list of 8"]),
    ("obstacle-not-boolean", "/v1/transport/geodesic", geo(obstacle=[[0] * 8] * 8), 422, ["obstacle", "true or false"]),
    (
        "obstacle-covers-the-source",
        "/v1/transport/geodesic",
        geo(obstacle=[[2 <= i <= 5 and 2 <= j <= 5 for j in range(8)] for i in range(8)]),
        422,
        ["obstacle", "covers"],
    ),
    (
        "unbalanced-negative-length-scale",
        "/v1/transport/geodesic",
        geo(unbalanced={"length_scale": -1.0}),
        422,
        ["length_scale", "greater than 0"],
    ),
    (
        "potential-nan",
        "/v1/transport/geodesic",
        json.dumps(geo(potential=[[0.0] * 7 + [12345.5]] + [[0.0] * 8] * 7)).replace("12345.5", "NaN"),
        422,
        ["potential", "finite"],
    ),
    (
        "obstacle-static",
        "/v1/transport/geodesic",
        geo(method="static", obstacle=[[False] * 8] * 8),
        422,
        ["obstacle", "proximal and ipopt"],
    ),
    (
        "unbalanced-identify-static",
        "/v1/models/identify",
        {
            "observations": [{"time": 0.0, "density": G2}, {"time": 1.0, "density": G2}],
            "grid": {"lower": [-3.0, -3.0], "upper": [3.0, 3.0], "shape": [8, 8]},
            "method": "static",
            "unbalanced": {"length_scale": 1.0},
        },
        422,
        ["unbalanced", "proximal and ipopt"],
    ),
]


@pytest.mark.parametrize("path,body,status,words", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_is_a_problem_that_names_it(client, path, body, status, words):
    if isinstance(body, str):
        r = client.post(path, content=body, headers={"content-type": "application/json"})
    else:
        r = client.post(path, json=body)
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == "application/problem+json"
    problem = r.json()
    assert problem["status"] == status and problem["title"] and problem["type"]
    text = json.dumps(problem, ensure_ascii=False)
    for word in words:
        assert word in text, f"{word!r} not in {text}"
    # and the service keeps serving
    assert client.get("/healthz").status_code == 200
    assert client.post("/v1/wasserstein", json=w(G2)).status_code == 200


def test_table_is_large_enough():
    assert len(CASES) >= 40


# the module on one xdist worker: its module-scoped app with small limits starts once
pytestmark = pytest.mark.xdist_group("bad_input")


@pytest.fixture(scope="module")
def small_client():
    settings = Settings(
        workers=1,
        max_dimension=3,
        max_samples=10,
        max_grid_cells=50,
        max_path_steps=4,
        max_body_bytes=4096,
        max_space_time_cells=200,
        max_ipopt_space_time_cells=80,
        max_response_values=200,
        max_simulation_steps=100,
    )
    with TestClient(create_app(settings), raise_server_exceptions=False) as c:
        yield wait_warm(c)


@pytest.mark.parametrize(
    "body,limit",
    [
        (w({"kind": "gaussian", "mean": [0.0] * 4, "cov": [[0.0] * 4] * 4}, G2), "max_dimension"),
        (w({"kind": "samples", "points": [[0.0]] * 11}, S2), "max_samples"),
        (
            w(
                {
                    "kind": "grid",
                    "grid": {"lower": [0.0, 0.0], "upper": [1.0, 1.0], "shape": [8, 8]},
                    "values": [[1.0] * 8] * 8,
                },
                S2,
            ),
            "max_grid_cells",
        ),
        ({**w(G2), "steps": [0.0, 0.1, 0.2, 0.3, 0.4]}, "max_path_steps"),
        (geo(grid={**GRID2, "shape": [5, 5]}, time_steps=9, path="/v1/transport/geodesic"), "max_space_time_cells"),
        (
            geo(grid={**GRID2, "shape": [5, 5]}, time_steps=4, method="ipopt", path="/v1/transport/geodesic"),
            "max_ipopt_space_time_cells",
        ),
        (
            geo(grid={**GRID2, "shape": [5, 5]}, frames=[0.0, 0.5, 1.0], path="/v1/transport/geodesic"),
            "max_response_values",
        ),
        (
            {
                "model": {
                    "grid": GRID1,
                    "horizons": [
                        {
                            "start": 0.0,
                            "end": 1.0,
                            "frames": [{"time": k / 9, "velocity": [[0.0] * 3]} for k in range(10)],
                        }
                    ],
                },
                "points": [[0.5]] * 10,
                "times": [1.0],
                "path": "/v1/models/simulate",
            },
            "max_simulation_steps",
        ),
    ],
)
def test_over_limit_requests_get_413_naming_the_limit(small_client, body, limit):
    body = dict(body)
    path = body.pop("path", "/v1/brenier-map" if "steps" in body else "/v1/wasserstein")
    r = small_client.post(path, json=body)
    assert r.status_code == 413, r.text
    assert r.headers["content-type"] == "application/problem+json"
    assert limit in r.json()["detail"] and f"DENSITRACK_{limit.upper()}" in r.json()["detail"]
    assert small_client.get("/healthz").status_code == 200


@pytest.mark.parametrize("path", ["/v1/brenier-map", "/v1/jobs"])
def test_a_body_over_a_limit_and_malformed_elsewhere_is_a_422_naming_both(small_client, path):
    """Which answer such a body gets must not depend on which field pydantic reaches first: the
    target's grid is over max_grid_cells and validated before the source, whose mean is not a
    vector (found by schemathesis: it was a 413, which a client cannot tell from a valid but
    large request)."""
    request = {
        "target": {"kind": "grid", "grid": {"lower": [0.0], "upper": [1.0], "shape": [10**9]}, "values": []},
        "source": {"kind": "gaussian", "mean": -6086, "cov": []},
    }
    body = request if path == "/v1/brenier-map" else {"kind": "brenier_map", "request": request}
    r = small_client.post(path, json=body)
    assert r.status_code == 422, r.text
    assert r.headers["content-type"] == "application/problem+json"
    locs = {".".join(map(str, e["loc"])) for e in r.json()["errors"]}
    prefix = "body." if path == "/v1/brenier-map" else "body.request."
    assert prefix + "source.mean" in locs, locs
    assert any("max_grid_cells" in e["msg"] for e in r.json()["errors"])  # the limit is named too
    # the same limit alone is still a 413
    request["source"] = {"kind": "gaussian", "mean": [0.0], "cov": [[1.0]]}
    r = small_client.post(path, json=body)
    assert r.status_code == 413, r.text
    assert "max_grid_cells" in r.json()["detail"]


def test_body_over_limit_is_refused_from_its_declared_length(small_client):
    body = json.dumps(w({"kind": "samples", "points": [[0.0]] * 2000}, S2))
    r = small_client.post("/v1/wasserstein", content=body, headers={"content-type": "application/json"})
    assert r.status_code == 413
    assert r.headers["content-type"] == "application/problem+json"
    assert "max_body_bytes" in r.json()["detail"]


def test_chunked_body_over_limit_is_refused_while_reading(small_client):
    sent = []

    def chunks():
        for _ in range(100):
            sent.append(1)
            yield b" " * 1000

    r = small_client.post("/v1/wasserstein", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413
    assert "max_body_bytes" in r.json()["detail"]
