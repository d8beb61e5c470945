"""Request examples shown in the OpenAPI document (and used as smoke tests)."""

from __future__ import annotations

from typing import Any, TypedDict


class Example(TypedDict):
    """An OpenAPI example object (as FastAPI's ``Example``, without importing FastAPI in workers)."""

    summary: str
    value: Any


_I2 = [[1.0, 0.0], [0.0, 1.0]]

WASSERSTEIN = {
    "gaussians": Example(
        summary="Two Gaussians (closed form)",
        value={
            "source": {"kind": "gaussian", "mean": [0.0, 0.0], "cov": _I2},
            "target": {"kind": "gaussian", "mean": [1.0, 2.0], "cov": [[2.0, 0.5], [0.5, 1.0]]},
        },
    ),
    "weighted_samples": Example(
        summary="Weighted samples (exact LP)",
        value={
            "source": {"kind": "samples", "points": [[0.0, 0.0], [1.0, 0.0]], "weights": [0.5, 0.5]},
            "target": {"kind": "samples", "points": [[0.0, 1.0], [1.0, 1.0], [2.0, 1.0]]},
        },
    ),
    "grids_1d": Example(
        summary="Two densities on a 1-D grid",
        value={
            "source": {"kind": "grid", "grid": {"lower": [0.0], "upper": [1.0], "shape": [4]}, "values": [1, 1, 0, 0]},
            "target": {"kind": "grid", "grid": {"lower": [0.0], "upper": [1.0], "shape": [4]}, "values": [0, 0, 1, 1]},
        },
    ),
}

BRENIER = {
    "gaussians": Example(
        summary="Affine Brenier map and McCann path between two Gaussians",
        value={
            "source": {"kind": "gaussian", "mean": [0.0, 0.0], "cov": _I2},
            "target": {"kind": "gaussian", "mean": [1.0, 2.0], "cov": [[2.0, 0.5], [0.5, 1.0]]},
            "steps": [0.0, 0.5, 1.0],
        },
    ),
    "samples": Example(
        summary="Discrete map between samples",
        value={
            "source": {"kind": "samples", "points": [[0.0, 0.0], [1.0, 0.0]]},
            "target": {"kind": "samples", "points": [[0.0, 1.0], [1.0, 1.0]]},
        },
    ),
    "monge_ampere": Example(
        summary="Gaussians on a 16² grid by the Monge–Ampère equation, evaluated at two points",
        value={
            "source": {"kind": "gaussian", "mean": [-0.2, 0.0], "cov": [[0.1, 0.0], [0.0, 0.1]]},
            "target": {"kind": "gaussian", "mean": [0.2, 0.1], "cov": [[0.15, 0.03], [0.03, 0.08]]},
            "method": "monge_ampere",
            "grid": {"lower": [-2.0, -2.0], "upper": [2.0, 2.0], "shape": [16, 16]},
            "steps": [0.0, 1.0],
            "evaluate": [[0.0, 0.0], [-0.3, 0.2]],
        },
    ),
}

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

_GRID_1D = {"lower": [0.0], "upper": [1.0], "shape": [8]}

GEODESIC = {
    "gaussians_2d": Example(
        summary="Two Gaussians on a 32×32 grid (proximal)",
        value={
            "source": {"kind": "gaussian", "mean": [-0.8, -0.8], "cov": [[0.1, 0.0], [0.0, 0.1]]},
            "target": {"kind": "gaussian", "mean": [0.8, 0.6], "cov": [[0.2, 0.05], [0.05, 0.1]]},
            "grid": {"lower": [-2.0, -2.0], "upper": [2.0, 2.0], "shape": [32, 32]},
            "time_steps": 16,
            "frames": [0.0, 0.5, 1.0],
        },
    ),
    "grids_1d_ipopt": Example(
        summary="Two 1-D grid densities, solved exactly by IPOPT",
        value={
            "source": {"kind": "grid", "grid": _GRID_1D, "values": [1, 2, 1, 0, 0, 0, 0, 0]},
            "target": {"kind": "grid", "grid": _GRID_1D, "values": [0, 0, 0, 0, 0, 1, 2, 1]},
            "time_steps": 8,
            "method": "ipopt",
            "frames": [0.0, 0.5, 1.0],
        },
    ),
}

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

JOBS = {
    "geodesic": Example(
        summary="A geodesic between two Gaussians as a job",
        value={"kind": "geodesic", "request": GEODESIC["gaussians_2d"]["value"], "time_limit": 600},
    ),
    "identify": Example(
        summary="Identify a model from three observations as a job",
        value={"kind": "identify", "request": IDENTIFY[next(iter(IDENTIFY))]["value"]},
    ),
    "wasserstein": Example(
        summary="Even a closed form can run as a job",
        value={"kind": "wasserstein", "request": WASSERSTEIN[next(iter(WASSERSTEIN))]["value"]},
    ),
}
