"""The static engine (back-and-forth method) beside its references, in one table from one run.

    python bench/static.py [--quick]

Rows:
* Gaussian → Gaussian (anisotropic covariances, on [−4, 4]²) at 64², 256², 1024²: seconds and
  W² against the Bures closed form, from the default (moment-matched) start and from the
  identity (the start of the authors' own code);
* the bench cases (translate, rescale, split, disk → ring on [0, 1]²) at 64²: seconds and W²
  against POT's exact LP on the cell centres (``ot.emd2``, its time beside);
* 3-D: a Gaussian translated and rescaled on 64³ (W² against its closed form);
* a 128² geodesic with 5 frames (split), static against proximal (T = 32) on the same
  densities: seconds of each, the speed-up, and W² between their midpoints over W² (POT, on a
  32² restriction: the LP of 128² is out of reach).
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")  # as in the service's workers
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
from _harness import machine, table

from ocp.core.grid import Grid, gaussian_on_grid
from ocp.geodesic import BenamouBrenierProblem, ProximalSolver
from ocp.static import StaticSolver, StaticTransportProblem, warm_up
from ocp.transport.gaussian import Gaussian, bures_squared
from tests.cases import GEODESIC_CASES, geodesic_case
from tests.references import grid_lp

A = Gaussian(np.array([-0.8, 0.3]), np.array([[0.6, 0.25], [0.25, 0.35]]))
B = Gaussian(np.array([0.9, -0.4]), np.array([[0.3, -0.15], [-0.15, 0.8]]))


def cases(n: int, d: int = 2):
    """(name, grid, source, target) of the shared cases (``ocp.cases``), as bench/geodesic.py runs them."""
    return [(name, *geodesic_case(name, n, d)) for name in GEODESIC_CASES]


def lp(grid, a, b):
    t0 = time.perf_counter()
    value = grid_lp(grid, a, b)
    return value, time.perf_counter() - t0


def timed(fn, repeat: int = 3):
    """The fastest of ``repeat`` runs (the machine's pauses are not the solver's), and its result."""
    best, out = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def restrict(f, k):
    n = f.shape[0] // k
    return f.reshape(n, k, n, k).sum(axis=(1, 3))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="no 1024², 64³ or 128² geodesic")
    args = ap.parse_args()
    print(f"machine: {machine()}")
    warm_up()
    rows = []

    def row(*cells):
        rows.append([str(c) for c in cells])
        print(" | ".join(rows[-1]), flush=True)

    for n in (64, 256) + (() if args.quick else (1024,)):
        grid = Grid((-4.0, -4.0), (4.0, 4.0), (n, n))
        mu, nu = gaussian_on_grid(A.mean, A.cov, grid).values, gaussian_on_grid(B.mean, B.cov, grid).values
        exact = bures_squared(A, B)
        for start in ("moments", "identity"):
            solver = StaticSolver(start=start)
            sec, r = timed(
                lambda solver=solver, grid=grid, mu=mu, nu=nu: solver(StaticTransportProblem(grid, mu, nu)),
                1 if n >= 1024 else 3,
            )
            row(
                f"gaussians {n}²",
                f"static ({start} start)",
                r.iterations,
                f"{sec:.3f}",
                f"{r.squared_distance:.5f}",
                f"{exact:.5f} (Bures)",
                "—",
                f"{100 * (r.squared_distance / exact - 1):+.3f} %",
            )
    for name, grid, a, b in cases(64):
        ref, ref_sec = lp(grid, a, b)
        sec, r = timed(lambda grid=grid, a=a, b=b: StaticSolver()(StaticTransportProblem(grid, a, b)))
        row(
            f"{name} 64²",
            "static",
            r.iterations,
            f"{sec:.3f}",
            f"{r.squared_distance:.5f}",
            f"{ref:.5f} (LP)",
            f"{ref_sec:.1f}",
            f"{100 * (r.squared_distance / ref - 1):+.3f} %",
        )
    if not args.quick:
        grid = Grid((-4.0,) * 3, (4.0,) * 3, (64,) * 3)
        a3 = Gaussian(np.array([-0.6, 0.2, 0.0]), np.diag([0.5, 0.4, 0.6]))
        b3 = Gaussian(np.array([0.7, -0.3, 0.4]), np.diag([0.3, 0.7, 0.45]))
        mu, nu = gaussian_on_grid(a3.mean, a3.cov, grid).values, gaussian_on_grid(b3.mean, b3.cov, grid).values
        sec, r = timed(lambda: StaticSolver()(StaticTransportProblem(grid, mu, nu)), 1)
        exact = bures_squared(a3, b3)
        row(
            "gaussians 64³",
            "static",
            r.iterations,
            f"{sec:.3f}",
            f"{r.squared_distance:.5f}",
            f"{exact:.5f} (Bures)",
            "—",
            f"{100 * (r.squared_distance / exact - 1):+.3f} %",
        )
        name, grid, a, b = cases(128)[2]
        frames = [0.0, 0.25, 0.5, 0.75, 1.0]

        def static_geodesic():
            r = StaticSolver()(StaticTransportProblem(grid, a, b))
            return r, [r.frame(s) for s in frames]

        def proximal_geodesic():
            r = ProximalSolver()(BenamouBrenierProblem(grid, a, b, 32))
            return r, [r.frame(s) for s in frames]

        s_sec, (s_r, s_frames) = timed(static_geodesic)
        p_sec, (p_r, p_frames) = timed(proximal_geodesic, 1)
        coarse = Grid((0.0, 0.0), (1.0, 1.0), (32, 32))
        between, _ = lp(coarse, restrict(s_frames[2].density, 4), restrict(p_frames[2].density, 4))
        row(
            "split 128², 5 frames",
            "static",
            s_r.iterations,
            f"{s_sec:.3f}",
            f"{s_r.squared_distance:.5f}",
            f"{p_r.squared_distance:.5f} (proximal)",
            f"{p_sec:.1f}",
            f"{100 * (s_r.squared_distance / p_r.squared_distance - 1):+.3f} %; {p_sec / s_sec:.0f}× faster; "
            f"W²(midpoints) / W² = {between / s_r.squared_distance:.4f}",
        )
    print()
    print(table(["case", "method", "iterations", "seconds", "W²", "reference", "reference s", "W² vs reference"], rows))


if __name__ == "__main__":
    main()
