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


def _bump(grid, mean, sd):
    x = grid.centres
    return np.exp(-0.5 * np.sum(((x - mean) / sd) ** 2, axis=1)).reshape(grid.shape)


def geodesic_case(name: str, n: int, d: int = 2):
    """(grid, source, target) on [0, 1]^d with n cells per axis: ``translate`` and ``rescale``
    (Gaussians), ``split`` (one bump into two), ``disk_ring`` (indicators, zero-density
    regions)."""
    from ocp.grid import Grid

    grid = Grid((0.0,) * d, (1.0,) * d, (n,) * d)
    if name == "translate":
        return grid, _bump(grid, np.full(d, 0.3), 0.08), _bump(grid, np.full(d, 0.7), 0.08)
    if name == "rescale":
        return grid, _bump(grid, np.full(d, 0.3), 0.06), _bump(grid, np.full(d, 0.65), 0.12)
    if name == "split":
        a, b = np.full(d, 0.25), np.full(d, 0.75)
        a[1:], b[1:] = 0.75, 0.25
        return grid, _bump(grid, np.full(d, 0.5), 0.1), _bump(grid, a, 0.07) + _bump(grid, b, 0.07)
    if name == "disk_ring":
        r = np.linalg.norm(grid.centres - 0.5, axis=1).reshape(grid.shape)
        return grid, (r < 0.2).astype(float), ((r > 0.3) & (r < 0.4)).astype(float)
    raise KeyError(name)


GEODESIC_CASES = ("translate", "rescale", "split", "disk_ring")


def grid_lp(grid, a: np.ndarray, b: np.ndarray) -> float:
    """Exact discrete W₂² between two densities on ``grid`` as masses on the cell centres."""
    import ot

    x = grid.centres
    return float(ot.emd2(a.ravel() / a.sum(), b.ravel() / b.sum(), ot.dist(x, x), numItermax=10**8))
