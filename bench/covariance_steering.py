"""Covariance steering: IPOPT (build and solve) beside the SDP relaxation (cvxpy + Clarabel).

    python bench/covariance_steering.py [--sizes 2x10,4x20,8x40,8x80] [--big 16x128] [--no-sdp-above 80]

One table from one run: per case (spring-coupled masses, n = 2·masses, m = masses, noise
D = 0.05 I) the n, N, terminal; for method ``ipopt`` the build seconds (first call; repeats
are cached), the solve seconds of a repeat call, iterations and NLP passes; for method
``dual`` (Newton on the dual, no build) its seconds; the SDP relaxation's solver seconds
(cvxpy + Clarabel) and each method's relative cost difference to it. Goals on 2 cores:
n = 8, N = 80 solved in ≤ 0.5 s and ≥ 5× faster than the SDP; n = 16, N = 128 solves.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")  # as in the service's workers
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
from _harness import machine, table

from ocp.cases import spring_chain
from ocp.covariance_steering import CovarianceSteeringProblem, StochasticSystem, solve_covariance
from ocp.references import covariance_sdp


def problem(masses: int, N: int, terminal: str) -> CovarianceSteeringProblem:
    A, B = spring_chain(masses)
    n = A.shape[0]
    r = np.random.default_rng(masses * 1000 + N)
    X = r.normal(size=(n, n))
    systems = tuple(StochasticSystem(A, B, 0.05 * np.eye(n)) for _ in range(N))
    return CovarianceSteeringProblem(
        systems, r.normal(size=n), X @ X.T + np.eye(n), np.zeros(n), 0.5 * np.eye(n), terminal
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="2x10,4x20,8x40,8x80")
    ap.add_argument("--big", default="16x128", help="cases run without the SDP reference")
    args = ap.parse_args()
    print(f"machine: {machine()}")
    rows = []
    cases = [(s, True) for s in args.sizes.split(",") if s] + [(s, False) for s in args.big.split(",") if s]
    for spec, with_sdp in cases:
        n, N = map(int, spec.split("x"))
        for terminal in ("exact", "bounded"):
            pr = problem(n // 2, N, terminal)
            t0 = time.perf_counter()
            first = solve_covariance(pr, time_limit=600)
            first_wall = time.perf_counter() - t0
            again = solve_covariance(pr, time_limit=600)
            dual = solve_covariance(pr, time_limit=600, method="dual")
            sdp_s, diff, diff_dual = "—", "—", "—"
            if with_sdp:
                sdp_cost, _, _, _status, solver_s = covariance_sdp(pr)
                sdp_s = solver_s
                diff = abs(again.cost - sdp_cost) / sdp_cost
                diff_dual = abs(dual.cost - sdp_cost) / sdp_cost
            rows.append(
                [
                    n,
                    N,
                    terminal,
                    first.build_seconds,
                    first_wall,
                    again.seconds,
                    again.iterations,
                    again.passes,
                    "yes" if again.certified else "no",
                    dual.seconds,
                    "yes" if dual.certified else "no",
                    sdp_s,
                    (sdp_s / again.seconds) if with_sdp else "—",
                    (sdp_s / dual.seconds) if with_sdp else "—",
                    diff,
                    diff_dual,
                ]
            )
            print(" ".join(map(str, rows[-1])), flush=True)
    print()
    print(
        table(
            [
                "n",
                "N",
                "terminal",
                "ipopt build s",
                "ipopt first call s",
                "ipopt solve s",
                "iters",
                "passes",
                "certified",
                "dual s",
                "certified",
                "SDP s",
                "SDP/ipopt",
                "SDP/dual",
                "ipopt Δcost",
                "dual Δcost",
            ],
            rows,
        )
    )


if __name__ == "__main__":
    main()
