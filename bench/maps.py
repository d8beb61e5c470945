"""The paper's Table I with numbers in it: the Brenier map on grids by every formulation the
service has, in one table from one run.

    python bench/maps.py [--quick]

Rows, for each method (lp, static, monge_ampere; the regularised variational SQP is not built —
docs/benchmarks.md says what was tried):
* Gaussian → Gaussian (anisotropic covariances, on [−1, 1]²) at 32², 64², 128²: seconds,
  iterations, W² against the Bures closed form, and the map's largest distance from the affine
  Brenier map over the source's 2σ ellipse, in cells;
* the bench cases split (one bump into two) and disk → ring (zero-density regions) at 32² and 64²:
  W² against POT's exact LP at 32² (``lp`` is that LP) and against the static engine at 64², and the
  push-forward's W² to the target (each cell's mass at its image, exact LP) over W².

``monge_ampere``'s status says which scheme's solution it returned (centred where the map is
smooth, monotone where it has a kink; see :mod:`ocp.maps.monge_ampere`). ``lp`` at 128² is not
run: its dense cost matrix of 16 384² cells is 2.1 GB and over the service's ``max_samples``
limit of positive cells; on split and disk → ring at 64² it is the reference's peer, not run.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")  # as in the service's workers
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from _harness import machine, table

from ocp import maps
from ocp.static import StaticTransportProblem, warm_up
from ocp.transport.gaussian import bures_squared
from tests.cases import MAP_SOURCE, MAP_TARGET, affine_map_error_cells, gaussian_map_case, geodesic_case
from tests.references import pushforward_lp


def _timed(problem, method):
    t0 = time.perf_counter()
    r = maps.solve(problem, method)
    return r, time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true", help="32² and 64² only")
    args = parser.parse_args()
    warm_up()
    sizes = (32, 64) if args.quick else (32, 64, 128)
    rows = []
    exact = bures_squared(MAP_SOURCE, MAP_TARGET)
    for n in sizes:
        problem = StaticTransportProblem(*gaussian_map_case(n))
        for method in maps.METHODS:
            if method == "lp" and n > 64:
                rows.append([f"Gaussians {n}²", method, "—", "not run (16 384² cost matrix, 2.1 GB)", "", "", "", ""])
                continue
            r, seconds = _timed(problem, method)
            error = f"{100 * (r.squared_distance / exact - 1):+.3f} % (closed form)"
            cells = f"{affine_map_error_cells(problem.grid, r.images):.3f}"
            rows.append([f"Gaussians {n}²", method, _status(r), f"{seconds:.3f}", r.iterations, error, cells, ""])
    for case in ("split", "disk_ring"):
        for n in (32, 64):
            problem = StaticTransportProblem(*geodesic_case(case, n))
            results = {}
            for method in ("static", "lp", "monge_ampere") if n == 32 else ("static", "monge_ampere"):
                results[method] = _timed(problem, method)
            name = "LP" if n == 32 else "static"
            reference = results["lp" if n == 32 else "static"][0].squared_distance
            for method in maps.METHODS:
                if method not in results:
                    rows.append([f"{case} {n}²", method, "—", "not run (the reference is static)", "", "", "", ""])
                    continue
                r, seconds = results[method]
                rows.append(
                    [
                        f"{case} {n}²",
                        method,
                        _status(r),
                        f"{seconds:.3f}",
                        r.iterations,
                        f"{100 * (r.squared_distance / reference - 1):+.3f} % ({name})",
                        "",
                        f"{100 * pushforward_lp(problem, r.images) / reference:.2f} %",
                    ]
                )
    print(f"bench/maps.py — {machine()}, {time.strftime('%Y-%m-%d')}\n")
    headers = [
        "case",
        "method",
        "status",
        "seconds",
        "iterations",
        "W² error",
        "map error (cells, 2σ)",
        "push-forward W² / W²",
    ]
    print(table(headers, rows))


def _status(r) -> str:
    """The status, and for monge_ampere the scheme whose solution it is."""
    return r.status if r.scheme is None else f"{r.status} ({r.scheme})"


if __name__ == "__main__":
    main()
