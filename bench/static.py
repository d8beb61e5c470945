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
  32² restriction: the LP of 128² is out of reach);
* two bumps at 64² shifted by 13, 3, 1 and 0 cells (where the sub-cell refinement once paid
  for nothing): seconds and W² against shift²;
* split and disk → ring at 1024² (the speed goal's cases), with 2 numba threads, with 1, and as
  the engine was before (1 thread, no coarse-to-fine), against their reference W².
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")  # as in the service's workers
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
from _harness import machine, table
from numba import config, set_num_threads
from scipy.integrate import quad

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
    grid, shifted = shift_case(64)
    for cells in (13, 3, 1, 0):
        sec, r = timed(lambda cells=cells: StaticSolver()(StaticTransportProblem(grid, shifted(0), shifted(cells))))
        exact = (cells / 64) ** 2
        row(
            f"two bumps shifted by {cells} cell{'s' if cells != 1 else ''}, 64²",
            "static",
            r.iterations,
            f"{sec:.3f}",
            f"{r.squared_distance:.3e}",
            f"{exact:.3e} (shift²)",
            "—",
            f"{100 * (r.squared_distance / exact - 1):+.3f} %" if cells else f"{r.squared_distance:.1e}",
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
        for name, grid, a, b in large_cases(1024):
            for label, threads, coarsest in (
                ("static, 2 threads", 2, "auto"),
                ("static, 1 thread", 1, "auto"),
                ("before: 1 thread, one level", 1, None),
            ):
                set_num_threads(min(threads, config.NUMBA_NUM_THREADS))
                sec, r = timed(
                    lambda grid=grid, a=a, b=b, coarsest=coarsest: StaticSolver(coarsest=coarsest)(
                        StaticTransportProblem(grid, a, b)
                    ),
                    1,
                )
                row(
                    f"{name} 1024²",
                    label,
                    r.iterations,
                    f"{sec:.2f}",
                    f"{r.squared_distance:.6f}",
                    f"{LARGE_REFERENCE[name]:.6f}",
                    "—",
                    f"{100 * (r.squared_distance / LARGE_REFERENCE[name] - 1):+.3f} %",
                )
            set_num_threads(config.NUMBA_NUM_THREADS)
    print()
    print(table(["case", "method", "iterations", "seconds", "W²", "reference", "reference s", "W² vs reference"], rows))


def shift_case(n: int):
    """The unit square at n², and the sum of two bumps shifted along x₁ by a number of cells."""
    grid = Grid((0.0, 0.0), (1.0, 1.0), (n, n))
    x = grid.centres

    def shifted(cells: int):
        dx = cells / n
        return (
            np.exp(-np.sum((x - [0.3 + dx, 0.4]) ** 2, axis=1) / (2 * 0.06**2))
            + 0.7 * np.exp(-np.sum((x - [0.45 + dx, 0.65]) ** 2, axis=1) / (2 * 0.05**2))
        ).reshape(grid.shape)

    return grid, shifted


def large_cases(n: int):
    """The cases of the static engine's speed goal, on the unit square at cell centres: one bump
    (0.5, 0.5), sd 0.1 → two bumps (0.25, 0.7) and (0.75, 0.3), sd 0.06, equal mass; the disk
    r < 0.2 → the ring 0.25 < r < 0.35 (indicators)."""
    grid = Grid((0.0, 0.0), (1.0, 1.0), (n, n))
    x = grid.centres

    def bump(m, sd):
        return np.exp(-0.5 * np.sum(((x - np.asarray(m)) / sd) ** 2, axis=1)).reshape(grid.shape)

    r = np.linalg.norm(x - 0.5, axis=1).reshape(grid.shape)
    return [
        ("split", grid, bump([0.5, 0.5], 0.1), bump([0.25, 0.7], 0.06) + bump([0.75, 0.3], 0.06)),
        ("disk → ring", grid, (r < 0.2).astype(float), ((r > 0.25) & (r < 0.35)).astype(float)),
    ]


#: W² of the large cases: split, the authors' code run to 251 iterations (ours agrees to 0.04 %);
#: disk → ring, the radial monotone map T(r) = √(0.0625 + 1.5 r²) by quadrature
LARGE_REFERENCE = {
    "split": 0.05963,
    "disk → ring": quad(lambda r: (np.sqrt(0.0625 + 1.5 * r * r) - r) ** 2 * 2 * r / 0.04, 0, 0.2)[0],
}


if __name__ == "__main__":
    main()
