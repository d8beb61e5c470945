"""Problem 1.3 for any densities through the API: grid methods in /v1/brenier-map and
/v1/models/refine, expression and composed output maps, /v1/models/outputs, and their bad input."""

from __future__ import annotations

import numpy as np
import ot
import pytest

from ocp.transport.gaussian import Gaussian, brenier_matrix
from service.settings import Settings
from tests.factories import gaussian_json, rng, samples_json

BOX = {"lower": [-2.0, -2.0], "upper": [2.0, 2.0], "shape": [32, 32]}
S0 = Gaussian(np.array([-0.2, 0.0]), np.array([[0.1, 0.0], [0.0, 0.1]]))
S1 = Gaussian(np.array([0.2, 0.1]), np.array([[0.15, 0.03], [0.03, 0.08]]))
H = ["x1 + 0.3*x2**2", "x2"]


def _h(x):
    return np.stack([x[:, 0] + 0.3 * x[:, 1] ** 2, x[:, 1]], axis=1)


def _w2(a, b) -> float:
    return float(ot.emd2(np.full(len(a), 1 / len(a)), np.full(len(b), 1 / len(b)), ot.dist(a, b), numItermax=10**8))


@pytest.mark.parametrize("method", ["lp", "static", "monge_ampere"])
def test_grid_methods_return_an_evaluable_grid_map_near_the_affine_one(client, method):
    points = [[0.0, 0.0], [-0.3, 0.2], [0.4, -0.4], [9.0, 0.0]]
    r = client.post(
        "/v1/brenier-map",
        json={
            "source": gaussian_json(S0.mean, S0.cov),
            "target": gaussian_json(S1.mean, S1.cov),
            "method": method,
            "grid": BOX,
            "steps": [0.0, 0.5, 1.0],
            "evaluate": points,
        },
    )
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["map"]["kind"] == "grid" and out["method"] == method and out["convergence"]["converged"]
    images = np.array(out["map"]["images"])
    assert images.shape == (2, 32, 32)
    gamma = brenier_matrix(S0.cov, S1.cov)
    exact = S1.mean + (np.array(points[:3]) - S0.mean) @ gamma.T
    np.testing.assert_allclose(out["evaluated"][:3], exact, atol=2 * 4 / 32)  # within 2 cells
    # outside the box: the value at the nearest point of the centres' box (x clamped to the last centre)
    np.testing.assert_allclose(out["evaluated"][3], images[:, -1, 15:17].mean(axis=1), atol=1e-12)
    cell = (4 / 32) ** 2
    for entry in out["path"]:
        rho = np.array(entry["density"])
        np.testing.assert_allclose(rho.sum() * cell, 1.0, rtol=1e-9)
        np.testing.assert_allclose(entry["distance_from_source"], entry["s"] * out["distance"], rtol=1e-12)


@pytest.mark.parametrize(
    "method, grid",
    [
        ("static", {"lower": [-2.5, -2.5], "upper": [2.5, 2.5], "shape": [32, 32]}),
        # the bench's box at 40²: oblong cells (0.238 × 0.175), a solve for the quick lane
        ("monge_ampere", {"lower": [-3.5, -3.5], "upper": [6.0, 3.5], "shape": [40, 40]}),
    ],
)
def test_a_nonlinear_output_map_refined_from_samples_outputs_like_the_measurement(client, method, grid):
    """h(x) = (x₁ + 0.3x₂², x₂); the true output is h sheared and shifted. β∘h at fresh states is as
    close to the measured samples as a fresh draw of the measurement is (within 50 %); h is far."""
    r = rng(1)
    cov, n = np.diag([0.3**2, 0.4**2]), 2000
    shear, shift = np.array([[1.0, 0.4], [0.0, 1.0]]), np.array([0.5, -0.3])

    def true_output(x):
        return _h(x) @ shear.T + shift

    def draw():
        return r.multivariate_normal([0.0, 0.0], cov, n)

    predicted, measured = _h(draw()), true_output(draw())
    out = client.post(
        "/v1/models/refine",
        json={
            "prediction": samples_json(predicted),
            "measurement": samples_json(measured),
            "output_map": {"kind": "expression", "states": ["x1", "x2"], "outputs": H},
            "method": method,
            "grid": grid,
            "rasterise": "kernel",
            "steps": [0.0, 1.0],
        },
    )
    assert out.status_code == 200, out.text
    body = out.json()
    refined = body["refined_output_map"]
    assert refined["kind"] == "composed" and refined["output"]["outputs"] == H
    assert refined["correction"]["kind"] == "grid" and body["distance_after"] < 0.1 * body["distance_before"]
    fresh = draw()
    ys = client.post("/v1/models/outputs", json={"output_map": refined, "states": fresh.tolist()})
    assert ys.status_code == 200, ys.text
    refined_w2 = _w2(np.array(ys.json()["outputs"]), measured)
    sampling = _w2(true_output(draw()), measured)
    assert refined_w2 < 1.5 * sampling
    assert _w2(_h(fresh), measured) > 50 * sampling  # the unrefined model is far


def test_gaussians_with_an_expression_map_compose_with_the_affine_correction(client):
    out = client.post(
        "/v1/models/refine",
        json={
            "prediction": gaussian_json(S0.mean, S0.cov),
            "measurement": gaussian_json(S1.mean, S1.cov),
            "output_map": {
                "kind": "expression",
                "states": ["a", "b"],
                "outputs": ["a + k*b**2", "b"],
                "parameters": {"k": 0.3},
            },
        },
    )
    assert out.status_code == 200, out.text
    refined = out.json()["refined_output_map"]
    assert refined["kind"] == "composed" and refined["correction"]["kind"] == "affine"
    x = rng(2).normal(size=(5, 2))
    ys = client.post("/v1/models/outputs", json={"output_map": refined, "states": x.tolist()}).json()["outputs"]
    gamma = brenier_matrix(S0.cov, S1.cov)
    np.testing.assert_allclose(ys, S1.mean + (_h(x) - S0.mean) @ gamma.T, rtol=1e-12, atol=1e-12)


def test_outputs_of_linear_and_expression_maps(client):
    x = rng(3).normal(size=(4, 2))
    lin = client.post(
        "/v1/models/outputs",
        json={"output_map": {"C": [[1, 2], [0, 1], [3, 0]], "offset": [1, 0, -1]}, "states": x.tolist()},
    )
    assert lin.status_code == 200, lin.text
    np.testing.assert_allclose(lin.json()["outputs"], x @ np.array([[1, 2], [0, 1], [3, 0]]).T + [1, 0, -1])
    expr = client.post(
        "/v1/models/outputs",
        json={
            "output_map": {"kind": "expression", "states": ["x1", "x2"], "outputs": ["sin(x1)*exp(x2)"]},
            "states": x.tolist(),
        },
    )
    np.testing.assert_allclose(expr.json()["outputs"], (np.sin(x[:, 0]) * np.exp(x[:, 1]))[:, None], rtol=1e-14)


def test_a_composed_grid_correction_interpolates_and_clamps(client):
    out = client.post(
        "/v1/models/outputs",
        json={
            "output_map": {
                "kind": "composed",
                "output": {"C": [[2.0]]},
                "correction": {
                    "kind": "grid",
                    "grid": {"lower": [0.0], "upper": [1.0], "shape": [2]},
                    "images": [[0.3, 0.9]],
                },
            },
            "states": [[0.25], [0.125], [5.0], [-1.0]],
        },
    )
    assert out.status_code == 200, out.text
    # h(x) = 2x: 0.5 (between the centres 0.25 and 0.75), 0.25 (a centre), 10 and −2 (clamped)
    np.testing.assert_allclose(out.json()["outputs"], [[0.6], [0.3], [0.9], [0.3]])


def test_an_output_map_that_is_not_finite_at_a_state_is_a_422_naming_it(client):
    out = client.post(
        "/v1/models/outputs",
        json={"output_map": {"kind": "expression", "states": ["x"], "outputs": ["log(x)"]}, "states": [[1.0], [-1.0]]},
    )
    assert out.status_code == 422 and "states[1]" in out.text


def _refine(client, **fields):
    body = {"prediction": gaussian_json(S0.mean, S0.cov), "measurement": gaussian_json(S1.mean, S1.cov)} | fields
    return client.post("/v1/models/refine", json=body)


def _loc(response):
    assert response.status_code == 422, response.text
    assert response.headers["content-type"].startswith("application/problem+json")
    return [e["loc"] for e in response.json()["errors"]]


def test_bad_refinement_input_names_the_field(client):
    three = {"C": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}
    assert ["body", "output_map", "C"] in _loc(_refine(client, output_map=three))
    unknown = {"kind": "expression", "states": ["x1", "x2"], "outputs": ["x1 + y"]}
    r = _refine(client, output_map=unknown)
    assert ["body", "output_map"] in _loc(r) and "unknown name 'y'" in r.text
    wrong_count = {"kind": "expression", "states": ["x1"], "outputs": ["x1"]}
    assert ["body", "output_map", "outputs"] in _loc(_refine(client, output_map=wrong_count))
    x = rng(4).normal(size=(20, 2))
    samples = _refine(
        client, prediction=samples_json(x), measurement=samples_json(x + 1), output_map={"C": [[1, 0], [0, 1]]}
    )
    assert ["body", "output_map"] in _loc(samples) and "grid method" in samples.text


def test_a_method_that_cannot_take_the_densities_is_a_422_naming_the_field(client):
    three_d = {"lower": [0, 0, 0], "upper": [1, 1, 1], "shape": [8, 8, 8]}
    g3 = gaussian_json([0.5, 0.5, 0.5], np.eye(3) * 0.01)
    r = client.post("/v1/brenier-map", json={"source": g3, "target": g3, "method": "monge_ampere", "grid": three_d})
    assert ["body", "method"] in _loc(r) and "1-D and 2-D" in r.text
    r = client.post("/v1/brenier-map", json={"source": g3, "target": g3, "method": "sqp", "grid": three_d})
    assert ["body", "method"] in _loc(r) and all(m in r.text for m in ("'lp'", "'static'", "'monge_ampere'"))
    r = _refine(client, grid=BOX)
    assert ["body", "grid"] in _loc(r)


def test_states_that_do_not_fit_the_output_map_are_a_422(client):
    r = client.post("/v1/models/outputs", json={"output_map": {"C": [[1, 0]]}, "states": [[1.0, 2.0], [1.0]]})
    assert ["body", "states", 1] in _loc(r)
    composed = {
        "kind": "composed",
        "output": {"C": [[1.0, 0.0]]},
        "correction": {"kind": "grid", "grid": BOX, "images": np.zeros((2, 32, 32)).tolist()},
    }
    r = client.post("/v1/models/outputs", json={"output_map": composed, "states": [[1.0, 2.0]]})
    assert ["body", "output_map", "correction"] in _loc(r)
    bad_images = composed | {"output": {"C": [[1.0, 0.0], [0.0, 1.0]]}}
    bad_images["correction"] = bad_images["correction"] | {"images": [[0.0]]}
    r = client.post("/v1/models/outputs", json={"output_map": bad_images, "states": [[1.0, 2.0]]})
    assert r.status_code == 422 and "images must be finite with shape [2, 32, 32]" in r.text


def test_the_lp_on_too_many_cells_is_refused_before_any_work(client):
    big = {"lower": [-2.0, -2.0], "upper": [2.0, 2.0], "shape": [128, 128]}
    r = _refine(client, method="lp", grid=big)
    assert r.status_code == 413 and "max_samples" in r.text


def test_a_path_too_large_to_answer_is_refused_before_any_work(client):
    big = {"lower": [-2.0, -2.0], "upper": [2.0, 2.0], "shape": [512, 512]}
    frames = Settings().max_response_values // 512**2 + 1  # the path's densities alone are over it
    r = _refine(client, method="static", grid=big, steps=[i / frames for i in range(frames + 1)])
    assert r.status_code == 413 and "max_response_values" in r.text


def test_an_encoded_array_with_a_boolean_in_its_shape_is_a_422(client):
    """Found by schemathesis: ``shape: [false]`` passed as an integer and numpy's reshape raised."""
    correction = {
        "kind": "grid",
        "grid": {"lower": [0.0], "upper": [1.0], "shape": [2]},
        "images": [[0.3, 0.9]],
        "potential": {"dtype": "float64", "shape": [False], "data": ""},
    }
    body = {"output_map": {"kind": "composed", "output": {"C": [[1.0]]}, "correction": correction}, "states": [[0.5]]}
    r = client.post("/v1/models/outputs", json=body)
    assert r.status_code == 422 and "encoded array" in r.text
    correction["potential"] = {"dtype": "float64", "shape": [2], "data": "AAAAAAAA8D8AAAAAAAAAQA=="}
    assert client.post("/v1/models/outputs", json=body).status_code == 200
