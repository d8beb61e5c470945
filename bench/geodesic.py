"""Benamou–Brenier geodesics: the proximal and IPOPT solvers beside the exact discrete LP.

    python bench/geodesic.py [--quick] [--three-d]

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

``--three-d``: only the 3-D rows, through the service (``densitrack serve``, default settings, a
geodesic job with base64 arrays in and out): a Gaussian translated and a ball (r < 0.2) to a shell
(0.3 < r < 0.4) on [0, 1]³ at 48³ × 32, proximal and static; then 64³ × 32 (proximal, with the
space-time and time limits raised). Per row: the solver's seconds, the job's wall time, the
workers' peak RSS, iterations, W² against the exact value (the Gaussians: |Δμ|², their truncation
at 3.75σ is below the digits shown; the ball → shell: the radial quadrature of the continuous
densities, and in brackets the 1-D W² of the gridded cells' radii, the gridded problem's radial
part). Goal: 48³ × 32 in ≤ 20 s and ≤ 1 GB, W² within 1 %.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")  # as in the service's workers
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
import ot
from _harness import encoded, machine, served, table, worker_peak_rss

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
    ap.add_argument("--three-d", action="store_true", help="only the 3-D rows, through the service")
    args = ap.parse_args()
    print(f"machine: {machine()}")
    if args.three_d:
        print(three_d())
        return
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


def ball_shell_exact(grid) -> tuple[float, float]:
    """W² of the uniform ball r < 0.2 to the shell 0.3 < r < 0.4 by the radial quadrature of the
    monotone radial map, and the 1-D W² of the gridded cells' radii (the gridded pair's radial part)."""
    from scipy.integrate import quad

    def image(r):
        return (0.3**3 + (r / 0.2) ** 3 * (0.4**3 - 0.3**3)) ** (1 / 3)

    continuous = quad(lambda r: (image(r) - r) ** 2 * 3 * r**2 / 0.2**3, 0.0, 0.2)[0]
    _, a, b = geodesic_case("disk_ring", grid.shape[0], 3)
    r = np.linalg.norm(grid.centres - 0.5, axis=1)
    return continuous, float(ot.wasserstein_1d(r, r, a.ravel() / a.sum(), b.ravel() / b.sum(), p=2))


def three_d() -> str:
    import httpx

    runs = [
        (48, 32, ("proximal", "static"), {}),
        (64, 32, ("proximal",), {"DENSITRACK_MAX_SPACE_TIME_CELLS": 8_388_608, "DENSITRACK_SOLVER_TIME_LIMIT": 600}),
    ]
    rows = []
    for n, T, methods, settings in runs:
        with served(**settings) as url, httpx.Client(base_url=url, timeout=600) as client:
            for name in ("translate", "disk_ring"):
                grid, a, b = geodesic_case(name, n, 3)
                if name == "translate":
                    exact, note = 3 * 0.4**2, ""
                else:
                    exact, radial = ball_shell_exact(grid)
                box = {"lower": [0.0] * 3, "upper": [1.0] * 3, "shape": [n] * 3}
                for method in methods:
                    request = {
                        "source": {"kind": "grid", "grid": box, "values": encoded(a)},
                        "target": {"kind": "grid", "grid": box, "values": encoded(b)},
                        "time_steps": T,
                        "method": method,
                    }
                    t0 = time.perf_counter()
                    r = client.post("/v1/jobs?arrays=base64", json={"kind": "geodesic", "request": request})
                    r.raise_for_status()
                    job, peak = r.json()["id"], 0
                    while client.get(f"/v1/jobs/{job}").json()["state"] in ("queued", "running"):
                        peak = max(peak, worker_peak_rss())
                        time.sleep(0.1)
                    wall = time.perf_counter() - t0
                    result = client.get(f"/v1/jobs/{job}/result?arrays=base64").json()
                    peak = max(peak, worker_peak_rss())
                    conv, w2 = result["convergence"], result["squared_distance"]
                    if name == "disk_ring":
                        note = f" ({100 * (w2 / radial - 1):+.2f} %)"
                    rows.append(
                        [
                            "Gaussian translated" if name == "translate" else "ball → shell",
                            f"{n}³×{T}",
                            method,
                            conv["iterations"],
                            f"{conv['seconds']:.1f}",
                            f"{wall:.1f}",
                            f"{peak / 2**30:.2f}",
                            f"{w2:.6f}",
                            f"{exact:.6f}",
                            f"{100 * (w2 / exact - 1):+.2f} %{note}",
                            conv.get("status", "converged" if conv["converged"] else "—"),
                        ]
                    )
                    print(" | ".join(map(str, rows[-1])), flush=True)
    header = ["case", "grid×T", "method", "iterations", "solver s", "job s", "workers' peak GB", "W²", "exact W²"]
    return table([*header, "error", "status"], rows)


if __name__ == "__main__":
    main()
