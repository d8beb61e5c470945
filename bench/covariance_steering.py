"""Covariance steering: IPOPT (build and solve) beside the SDP relaxation (cvxpy + Clarabel).

    python bench/covariance_steering.py [--sizes 2x10,4x20,8x40,8x80] [--big 16x128] [--no-sdp-above 80]

One table from one run: per case (spring-coupled masses, n = 2·masses, m = masses, noise
D = 0.05 I) the n, N, terminal; the default method (``auto``) on its first call of that size,
which solver answered and whether certified; method ``dual`` again; for method ``ipopt`` the
build seconds (first call; repeats are cached), the solve seconds of a repeat call,
iterations and NLP passes (not on the big cases unless ``--ipopt-big``: their builds take
minutes); the SDP relaxation's solver seconds (cvxpy + Clarabel) and the relative cost
differences to it. Goals on 2 cores: by the default method n = 8, N = 32 ≤ 0.17 s and
N = 128 ≤ 0.75 s, n = 16, N = 128 ≤ 3 s.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")  # as in the service's workers
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
from _harness import machine, table

from ocp.control.covariance_steering import CovarianceSteeringProblem, StochasticSystem, solve_covariance
from tests.cases import spring_chain
from tests.references import covariance_sdp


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
    ap.add_argument("--sizes", default="2x10,4x20,8x32,8x40,8x80,8x128")
    ap.add_argument("--big", default="16x128", help="cases run without the SDP reference")
    ap.add_argument("--ipopt-big", action="store_true", help="run method ipopt on the big cases too (minutes of build)")
    args = ap.parse_args()
    print(f"machine: {machine()}")
    rows = []
    cases = [(s, True) for s in args.sizes.split(",") if s] + [(s, False) for s in args.big.split(",") if s]
    for spec, small in cases:
        n, N = map(int, spec.split("x"))
        for terminal in ("exact", "bounded"):
            pr = problem(n // 2, N, terminal)
            t0 = time.perf_counter()
            default = solve_covariance(pr, time_limit=600)  # auto: the first call of this size
            default_wall = time.perf_counter() - t0
            dual = solve_covariance(pr, time_limit=600, method="dual")
            build, solve, iters, passes, ipopt_cost = "—", "—", "—", "—", None
            if small or args.ipopt_big:
                first = solve_covariance(pr, time_limit=600, method="ipopt")
                again = solve_covariance(pr, time_limit=600, method="ipopt")
                build = first.build_seconds if not first.cached else "(cached)"
                solve, iters, passes, ipopt_cost = again.seconds, again.iterations, again.passes, again.cost
            sdp_s, diff, diff_ipopt = "—", "—", "—"
            if small:
                sdp = covariance_sdp(pr)
                sdp_cost, sdp_s = sdp.cost, sdp.solve_seconds
                diff = abs(default.cost - sdp_cost) / sdp_cost
                if ipopt_cost is not None:
                    diff_ipopt = abs(ipopt_cost - sdp_cost) / sdp_cost
            rows.append(
                [
                    n,
                    N,
                    terminal,
                    default_wall,
                    default.solver,
                    "yes" if default.certified else "no",
                    dual.seconds,
                    build,
                    solve,
                    iters,
                    passes,
                    sdp_s,
                    (sdp_s / default_wall) if small else "—",
                    diff,
                    diff_ipopt,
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
                "default s (first call)",
                "answered by",
                "certified",
                "dual s (again)",
                "ipopt build s",
                "ipopt solve s (cached)",
                "ipopt iterations",
                "ipopt passes",
                "SDP s",
                "SDP / default",
                "default Δcost vs SDP",
                "ipopt Δcost vs SDP",
            ],
            rows,
        )
    )


if __name__ == "__main__":
    main()
