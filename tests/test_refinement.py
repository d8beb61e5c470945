"""Problem 1.3: the paper's Section V example through /v1/models/refine, against POT."""

from __future__ import annotations

import numpy as np
import ot.gaussian as potg
import pytest

from tests.factories import gaussian_json, paper_refinement_case, rng, samples_json

STEPS = [0.0, 0.125, 0.25, 0.5, 0.75, 1.0]


@pytest.mark.parametrize("j", [1, 2, 3])
def test_paper_section_v_refinement(client, j):
    mu_hat, S_hat, mu, S, C_hat = paper_refinement_case(j)
    r = client.post(
        "/v1/models/refine",
        json={
            "prediction": gaussian_json(mu_hat, S_hat),
            "measurement": gaussian_json(mu, S),
            "output_map": {"C": C_hat.tolist()},
            "steps": STEPS,
        },
    )
    assert r.status_code == 200, r.text
    out = r.json()
    gamma, offset = potg.bures_wasserstein_mapping(mu_hat, mu, S_hat, S)  # Γ(j), independently
    w = potg.bures_wasserstein_distance(mu_hat, mu, S_hat, S)  # W(j)
    np.testing.assert_allclose(out["map"]["matrix"], gamma, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(out["map"]["offset"], offset, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(out["distance_before"], w, rtol=1e-8)
    assert out["distance_after"] < 1e-6 * w
    # β∘h for h(x) = Ĉ x: y = (Γ Ĉ) x + (μ − Γ μ̂)
    np.testing.assert_allclose(out["refined_output_map"]["C"], gamma @ C_hat, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(out["refined_output_map"]["offset"], mu - gamma @ mu_hat, rtol=1e-8, atol=1e-10)
    for entry, s in zip(out["path"], STEPS, strict=True):
        # the paper's Theorem 2: mean and covariance of the s-th synthetic-time PDF
        Ts = (1 - s) * np.eye(2) + s * gamma
        np.testing.assert_allclose(entry["mean"], (1 - s) * mu_hat + s * mu, rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(entry["cov"], Ts @ S_hat @ Ts, rtol=1e-8, atol=1e-10)
        # W(s) = s·W, with W(s) recomputed by POT from the returned interpolant
        w_s = potg.bures_wasserstein_distance(mu_hat, np.asarray(entry["mean"]), S_hat, np.asarray(entry["cov"]))
        np.testing.assert_allclose(entry["distance_from_source"], s * w, rtol=1e-8, atol=1e-8)
        np.testing.assert_allclose(w_s, s * w, rtol=1e-7, atol=5e-7)  # POT's Bures cancels near s = 0


def test_refined_output_map_carries_the_models_offset(client):
    r = rng(3)
    C = r.normal(size=(2, 4))
    c = np.array([1.0, -2.0])
    mu_hat, mu = r.normal(size=2), r.normal(size=2)
    S_hat, S = np.diag([1.0, 2.0]), np.array([[2.0, 0.3], [0.3, 0.5]])
    out = client.post(
        "/v1/models/refine",
        json={
            "prediction": gaussian_json(mu_hat, S_hat),
            "measurement": gaussian_json(mu, S),
            "output_map": {"C": C.tolist(), "offset": c.tolist()},
        },
    ).json()
    gamma, _ = potg.bures_wasserstein_mapping(mu_hat, mu, S_hat, S)
    x = r.normal(size=4)
    beta_of_h = mu + gamma @ (C @ x + c - mu_hat)
    refined = np.asarray(out["refined_output_map"]["C"]) @ x + np.asarray(out["refined_output_map"]["offset"])
    np.testing.assert_allclose(refined, beta_of_h, atol=1e-10)


def test_sample_refinement_gives_a_discrete_map_and_refuses_an_output_map(client):
    r = rng(4)
    x, y = r.normal(size=(30, 2)), r.normal(size=(30, 2)) + 1
    ok = client.post("/v1/models/refine", json={"prediction": samples_json(x), "measurement": samples_json(y)})
    assert ok.status_code == 200, ok.text
    assert ok.json()["map"]["kind"] == "discrete"
    # equal-weight samples: the plan is a permutation, so the images are the target (W² ~ eps)
    assert ok.json()["distance_after"] < 1e-6 * ok.json()["distance_before"]
    bad = client.post(
        "/v1/models/refine",
        json={"prediction": samples_json(x), "measurement": samples_json(y), "output_map": {"C": [[1, 0], [0, 1]]}},
    )
    assert bad.status_code == 422
    assert bad.json()["errors"][0]["loc"] == ["body", "output_map"]
