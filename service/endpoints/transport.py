"""Transport endpoints: W₂ distances, Brenier maps and W₂ geodesics — their costs, solve functions,
examples and registry entries.
"""

from __future__ import annotations

from models.transport import (
    BrenierMapRequest,
    BrenierMapResponse,
    GeodesicRequest,
    GeodesicResponse,
    WassersteinRequest,
    WassersteinResponse,
)
from ocp.transport import distances
from service.endpoints.common import (
    _I2,
    BASE_COST,
    _cells,
    _entropic_cost,
    _extensions_factor,
    _geodesic_cost,
    _grid_map,
    _lp_cost,
    _map_cost,
    _points,
    _solve,
    entropic_solve,
    finite,
)
from service.endpoints.registry import Endpoint, Example, register


def wasserstein_cost(body: WassersteinRequest) -> float:
    return BASE_COST + _lp_cost(_points(body.source), _points(body.target))


def brenier_map_cost(body: BrenierMapRequest) -> float:
    if body.is_entropic():
        return _entropic_cost(body)
    if body.on_grid():
        return _map_cost(body)
    return BASE_COST + _lp_cost(_points(body.source), _points(body.target))


def geodesic_cost(body: GeodesicRequest) -> float:
    return _extensions_factor(body) * _geodesic_cost(
        body.method,
        _cells(body.resolved_grid()),
        body.time_steps,
        len(body.frames),
        body.tolerance,
        body.max_iterations,
    )


def wasserstein_json(body: WassersteinRequest, time_limit: float) -> bytes:
    result = finite(distances.wasserstein(body.source.to_ocp(), body.target.to_ocp()))
    return WassersteinResponse.of(result).model_dump_json().encode()


def brenier_map_json(body: BrenierMapRequest, time_limit: float) -> bytes:
    if body.is_entropic():
        result, seconds = entropic_solve(body, time_limit)
        response = BrenierMapResponse.of_entropic(finite(result), body.steps, seconds, body.evaluate)
        return response.model_dump_json().encode()
    if body.on_grid():
        _, result = _grid_map(body, time_limit)
        response = BrenierMapResponse.of_grid(result, body.resolved_grid(), body.steps, body.evaluate)
        return response.model_dump_json().encode()
    result = finite(distances.brenier(body.source.to_ocp(), body.target.to_ocp(), body.steps))
    return BrenierMapResponse.of(result, body.evaluate).model_dump_json().encode()


def _solve_geodesic(problem, body, time_limit: float, **options):
    """The geodesic (or, for ``static``, the Brenier map it interpolates; its frames are
    interpolations of finite arrays). The solvers load at the first call: the service's process
    never runs one, and a worker has them before its first task (``ocp.warm_up``)."""
    from ocp import geodesic

    return _solve(geodesic.solve, problem, body, time_limit, **options)


def geodesic_json(body: GeodesicRequest, time_limit: float) -> bytes:
    result = _solve_geodesic(body.to_ocp(), body, time_limit)
    return GeodesicResponse.of(result, body.resolved_grid(), body.frames).model_dump_json().encode()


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
    "entropic": Example(
        summary="The entropic map between samples in 3-D, evaluable anywhere",
        value={
            "source": {
                "kind": "samples",
                "points": [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 1.0, 1.0]],
            },
            "target": {
                "kind": "samples",
                "points": [[2.0, 0.0, 0.0], [3.5, 0.0, 0.0], [2.0, 1.5, 0.0], [2.0, 0.0, 1.5], [3.5, 1.5, 1.5]],
            },
            "method": "entropic",
            "epsilon": 0.1,
            "evaluate": [[0.5, 0.5, 0.5]],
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


# -- the entries ------------------------------------------------------------------------------

register(
    Endpoint(
        "wasserstein",
        "/v1/wasserstein",
        "transport",
        "2-Wasserstein distance between two densities",
        "W₂ by the Bures closed form (two Gaussians), the exact network-simplex LP (weighted samples, "
        "any d), the quantile formula (1-D) or on cell centres (grids); ``method`` says which.",
        WassersteinRequest,
        WassersteinResponse,
        wasserstein_json,
        WASSERSTEIN,
        wasserstein_cost,
    )
)

register(
    Endpoint(
        "brenier_map",
        "/v1/brenier-map",
        "transport",
        "Brenier map and displacement interpolation",
        "For Gaussians the affine map ``x ↦ μ1 + Γ(x − μ0)`` and McCann's interpolants (mean, cov) at "
        "each ``s``; for samples the barycentric projection of the optimal plan; with a grid method "
        "(``lp``, ``static``, ``monge_ampere``: the paper's Table I) the map on a grid, evaluable at any "
        "point, and the displacement interpolant's density at each ``s``.",
        BrenierMapRequest,
        BrenierMapResponse,
        brenier_map_json,
        BRENIER,
        brenier_map_cost,
    )
)

register(
    Endpoint(
        "geodesic",
        "/v1/transport/geodesic",
        "transport",
        "Benamou–Brenier geodesic between two densities on a grid",
        "The curve ρ(·, s), s ∈ [0, 1], of least kinetic energy from ``source`` to ``target``, with its "
        "velocity v(·, s) and W₂², on the staggered space-time grid of Papadakis, Peyré & Oudet with "
        "T = ``time_steps`` (``proximal``, ``ipopt``), or as the displacement interpolation of the "
        "static Brenier map (``static``). Densities other than grid densities are put on ``grid`` "
        "(Gaussians by their PDF at the cell centres, samples with PDF values by linear interpolation, "
        "weighted samples by binning). A solve that stops at its iteration or time limit returns its "
        "last iterate with ``convergence.converged: false``.",
        GeodesicRequest,
        GeodesicResponse,
        geodesic_json,
        GEODESIC,
        geodesic_cost,
    )
)
