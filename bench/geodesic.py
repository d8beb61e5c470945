"""Benamou–Brenier geodesics: the proximal and IPOPT solvers beside the exact discrete LP.

    python bench/geodesic.py [--quick]

One table from one run. Per case (on [0, 1]^d: a Gaussian translated; translated and
rescaled; one bump splitting into two; a disk to a ring) and grid × time steps: the
method, iterations, seconds (for IPOPT the build of a first call apart, and the solve of a
call, which is what repeats cost), W₂², the exact discrete W₂² of the same gridded densities (POT ``ot.emd2``
on the cell centres; in 1-D the exact quantile formula) with the time of ``ot.emd2``, and
the relative error. Beyond 64² the LP's n² cost matrix is not run ("—"). Goals on 2 cores:
64²×32 within 1 % of the LP in ≤ 3 s, 128²×32 ≤ 15 s, 32³×16 ≤ 30 s (proximal); 1-D
256×32 ≤ 0.5 s and 32²×16 ≤ 10 s (ipopt).

A second table, the extensions only the dynamic form has, each beside the same case without it
(proximal, 64²×32; goal ≤ 1.5× its time): the wall case of ``ocp.cases.wall_case`` with and
without its obstacle (W against the centre's shortest path through the gap, the largest mass
share inside the wall over the frames), and the translated Gaussian balanced and unbalanced
(δ = 0.3, the target's mass 1.5×).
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

from ocp.geodesic import BenamouBrenierProblem, IpoptSolver, ProximalSolver
from tests.cases import GEODESIC_CASES, geodesic_case, wall_case


def exact(grid, a, b):
    """(W₂², seconds of the exact computation) — ``ot.emd2`` on the cell centres; 1-D quantiles."""
    a, b = a.ravel() / a.sum(), b.ravel() / b.sum()
    t0 = time.perf_counter()
    if grid.dim == 1:
        x = grid.axes()[0]
        value = float(ot.wasserstein_1d(x, x, a, b, p=2))
    else:
        x = grid.centres
        value = float(ot.emd2(a, b, ot.dist(x, x), numItermax=10**8))
    return value, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="only 1-D, 32² and 64²")
    args = ap.parse_args()
    print(f"machine: {machine()}")
    runs = [  # (d, n, T, methods, exact?)
        (1, 256, 32, ("ipopt", "proximal"), True),
        (2, 32, 16, ("ipopt", "proximal"), True),
        (2, 64, 32, ("proximal",), True),
    ]
    if not args.quick:
        runs += [(2, 128, 32, ("proximal",), False), (3, 32, 16, ("proximal",), False)]
    rows = []
    for d, n, T, methods, with_exact in runs:
        for name in GEODESIC_CASES:
            if d != 2 and name == "split":
                continue
            grid, a, b = geodesic_case(name, n, d)
            problem = BenamouBrenierProblem(grid, a, b, T)
            ref, ref_s = exact(grid, a, b) if with_exact else (None, None)
            for method in methods:
                build = None
                result = (IpoptSolver() if method == "ipopt" else ProximalSolver())(problem)
                solve_s = result.seconds - result.build_seconds
                if method == "ipopt":
                    build = result.build_seconds  # first call of this structure; repeats reuse it
                err = "—" if ref is None else f"{100 * (result.squared_distance / ref - 1):+.3f} %"
                rows.append(
                    [
                        name,
                        "×".join(map(str, grid.shape)) + f"×{T}",
                        method,
                        result.iterations,
                        "—" if build is None else f"{build:.2f}",
                        f"{solve_s:.2f}",
                        f"{result.squared_distance:.6f}",
                        "—" if ref is None else f"{ref:.6f}",
                        err,
                        "—" if ref_s is None else f"{ref_s:.2f}",
                        "yes" if result.converged else "no",
                    ]
                )
                print(" | ".join(map(str, rows[-1])), flush=True)
    print()
    print(
        table(
            [
                "case",
                "grid×T",
                "method",
                "iterations",
                "build s",
                "solve s",
                "W₂²",
                "exact W₂²",
                "error",
                "exact s",
                "converged",
            ],
            rows,
        )
    )
    print()
    print(extensions())


def extensions() -> str:
    rows = []
    grid, a, b, wall, path = wall_case(64)
    _, c, e = geodesic_case("translate", 64)
    c, e = c / (c.sum() * grid.cell_volume), e / (e.sum() * grid.cell_volume)  # unit masses (1 → 1.5 below)
    cases = [
        ("wall", "none", BenamouBrenierProblem(grid, a, b, 32)),
        ("wall", "obstacle", BenamouBrenierProblem(grid, a, b, 32, obstacle=wall)),
        ("translate", "none", BenamouBrenierProblem(grid, c, e, 32)),
        ("translate", "unbalanced δ = 0.3, mass ×1.5", BenamouBrenierProblem(grid, c, 1.5 * e, 32, length_scale=0.3)),
    ]
    base = {}
    for name, extra, problem in cases:
        r = ProximalSolver()(problem)
        base.setdefault(name, r.seconds)
        inside = "—"
        if problem.obstacle is not None:
            share = np.abs(r.density[:, problem.obstacle]).sum(axis=1) / np.abs(r.density).reshape(33, -1).sum(axis=1)
            inside = f"{share.max():.1e}"
        vs_path = f"{100 * (np.sqrt(r.squared_distance) / path - 1):+.2f} %" if name == "wall" else "—"
        masses = (
            f"{r.frame(0.0).density.sum() * grid.cell_volume:.3f} → {r.frame(1.0).density.sum() * grid.cell_volume:.3f}"
        )
        rows.append(
            [
                name,
                extra,
                r.iterations,
                f"{r.seconds:.2f}",
                f"{r.seconds / base[name]:.2f}",
                f"{r.squared_distance:.6f}",
                vs_path,
                inside,
                masses,
                "yes" if r.converged else "no",
            ]
        )
        print(" | ".join(map(str, rows[-1])), flush=True)
    header = ["case", "extension", "iterations", "seconds", "× without", "W² (WFR²)", "W vs shortest path"]
    return table([*header, "max mass share in the wall", "masses", "converged"], rows)


if __name__ == "__main__":
    main()
