"""The paper's Table I with numbers in it: the Brenier map on grids by every formulation the
service has, in one table from one run.

    python bench/brenier.py [--quick]

Rows:
* Gaussian → Gaussian (anisotropic covariances, on [−1, 1]²) at 32², 64², 128²: seconds, W²
  against the Bures closed form, and the map's largest distance from the affine Brenier map over
  the source's 2σ ellipse, in cells;
* the bench cases split (one bump into two) and disk → ring (zero-density regions) at 48²: W²
  against POT's exact LP (``lp`` is that LP), and the push-forward's W² to the target (each cell's
  mass at its image, exact LP) over W².
``lp`` at 128² is not run: its dense cost matrix of 16 384² cells is 2.1 GB and over the service's
``max_samples`` limit of positive cells.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")  # as in the service's workers
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
import ot
from _harness import machine, table

from ocp import maps
from ocp.cases import geodesic_case
from ocp.gaussian import Gaussian, brenier_matrix, bures_squared
from ocp.grid import Grid, gaussian_on_grid
from ocp.static import StaticTransportProblem, warm_up

G0 = Gaussian(np.array([-0.1, 0.05]), np.array([[0.04, 0.01], [0.01, 0.03]]))
G1 = Gaussian(np.array([0.15, -0.1]), np.array([[0.03, -0.012], [-0.012, 0.05]]))


def gaussian_problem(n: int) -> StaticTransportProblem:
    grid = Grid((-1.0, -1.0), (1.0, 1.0), (n, n))
    return StaticTransportProblem(
        grid, gaussian_on_grid(G0.mean, G0.cov, grid).values, gaussian_on_grid(G1.mean, G1.cov, grid).values
    )


def map_error_cells(problem, r) -> float:
    x = problem.grid.centres
    exact = G1.mean + (x - G0.mean) @ brenier_matrix(G0.cov, G1.cov).T
    bulk = np.einsum("ni,ij,nj->n", x - G0.mean, np.linalg.inv(G0.cov), x - G0.mean) < 4
    return float(np.abs(r.images.reshape(2, -1).T - exact)[bulk].max() / problem.grid.spacing[0])


def push_ratio(problem, r, w2: float) -> float:
    g = problem.grid
    a, b = problem.source.ravel() * g.cell_volume, problem.target.ravel() * g.cell_volume
    keep = a > 0
    images = r.images.reshape(2, -1).T[keep]
    return float(ot.emd2(a[keep], b, ot.dist(images, g.centres), numItermax=10**8)) / w2


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true", help="32² and 64² only")
    args = parser.parse_args()
    warm_up()
    sizes = (32, 64) if args.quick else (32, 64, 128)
    rows = []
    exact = bures_squared(G0, G1)
    for n in sizes:
        problem = gaussian_problem(n)
        for method in maps.METHODS:
            if method == "lp" and n > 64:
                rows.append([f"Gaussians {n}²", method, "—", "not run (16 384² cost matrix, 2.1 GB)", "", "", ""])
                continue
            t0 = time.perf_counter()
            r = maps.solve(problem, method)
            seconds = time.perf_counter() - t0
            rows.append(
                [
                    f"Gaussians {n}²",
                    method,
                    r.status,
                    f"{seconds:.3f}",
                    f"{100 * (r.squared_distance / exact - 1):+.3f} % (closed form)",
                    f"{map_error_cells(problem, r):.3f}",
                    "",
                ]
            )
    for case in ("split", "disk_ring"):
        problem = StaticTransportProblem(*geodesic_case(case, 48))
        lp = None
        for method in maps.METHODS:
            t0 = time.perf_counter()
            r = maps.solve(problem, method)
            seconds = time.perf_counter() - t0
            lp = r if method == "lp" else lp
            assert lp is not None
            rows.append(
                [
                    f"{case} 48²",
                    method,
                    r.status,
                    f"{seconds:.3f}",
                    f"{100 * (r.squared_distance / lp.squared_distance - 1):+.3f} % (LP)",
                    "",
                    f"{100 * push_ratio(problem, r, lp.squared_distance):.2f} %",
                ]
            )
    print(f"bench/brenier.py — {machine()}, {time.strftime('%Y-%m-%d')}\n")
    headers = ["case", "method", "status", "seconds", "W² error", "map error (cells, 2σ)", "push-forward W² / W²"]
    print(table(headers, rows))


if __name__ == "__main__":
    main()
