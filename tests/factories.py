"""Problem factories shared by the tests (seeded; no test draws unseeded randomness)."""

from __future__ import annotations

import numpy as np


def rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


def spd(r: np.random.Generator, d: int, floor: float = 0.1) -> np.ndarray:
    X = r.normal(size=(d, d))
    return X @ X.T + floor * np.eye(d)


def gaussian_json(mean, cov, kind: bool = True) -> dict:
    g = {"mean": np.asarray(mean, float).tolist(), "cov": np.asarray(cov, float).tolist()}
    return {"kind": "gaussian", **g} if kind else g


def samples_json(points, weights=None) -> dict:
    d = {"kind": "samples", "points": np.asarray(points, float).tolist()}
    if weights is not None:
        d["weights"] = np.asarray(weights, float).tolist()
    return d


def paper_refinement_case(j: int):
    """Halder & Bhattacharya, Section V: true (A, C), model (Â, Ĉ), x0 ~ N(μ0, P0), at time j.

    Returns (prediction mean, prediction cov, measurement mean, measurement cov, Ĉ)."""
    A = np.array([[0.4, -0.1], [2.0, 0.6]])
    A_hat = np.array([[0.2, -0.7], [-0.7, 0.1]])
    C = np.array([[-1.0, 0.03], [-0.2, 0.8]])
    C_hat = np.eye(2)
    mu0 = np.array([1.0, 3.0])
    P0 = np.array([[10.0, 6.0], [6.0, 7.0]])
    true_out = C @ np.linalg.matrix_power(A, j)
    model_out = C_hat @ np.linalg.matrix_power(A_hat, j)
    return (
        model_out @ mu0,
        model_out @ P0 @ model_out.T,
        true_out @ mu0,
        true_out @ P0 @ true_out.T,
        C_hat,
    )
