"""Covariance steering with chance constraints: IPOPT on the joint NLP beside the iterated
convex relaxation (cvxpy + Clarabel), in one run.

    python bench/chance_steering.py

Cases: the planar double integrator of the tests (n = 4, m = 2, N = 20; the position kept at
y ≥ 0.15 over steps 8–12 with ε = 0.05, or the x-acceleration below 0.33 at every step), and
the spring-coupled masses of ``bench/covariance_steering.py`` at n = 8, N = 40 with the first
mass kept below 0.5 over steps 10–30 (ε = 0.05). Per case: the seconds of a cold call (the
unconstrained certified optimum by the dual, the symbolic build, IPOPT), of a repeat call
(the build cached), IPOPT's iterations, the cost's excess over the unconstrained optimum, the
relaxation's Clarabel seconds (all its iterations) and the relative cost difference to it.
Goals on 2 cores: n = 4, N = 20 ≤ 0.5 s and n = 8, N = 40 ≤ 3 s, cold.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")  # as in the service's workers
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np
from _harness import machine, table
from covariance_steering import problem as chain

from ocp.control.covariance_steering import ChanceConstraint, steer
from tests.references import chance_steering_sdp
from tests.test_chance_steering import DETOUR, THROTTLE, double_integrator


def cases():
    yield "double integrator, state (y ≥ 0.15, steps 8–12)", double_integrator([DETOUR])
    yield "double integrator, input (u_x ≤ 0.33, all steps)", double_integrator([THROTTLE])
    base = chain(4, 40, "exact")
    a = np.zeros(base.n)
    a[0] = 1.0
    yield (
        "8 masses → 4, N = 40, x₁ ≤ 0.5 (steps 10–30)",
        replace(base, chance_constraints=(ChanceConstraint("state", a, 0.5, 0.05, tuple(range(10, 31))),)),
    )


def main() -> None:
    print(f"machine: {machine()}\n")
    rows = []
    for name, pr in cases():
        t0 = time.perf_counter()
        cold = steer(pr)
        cold_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        again = steer(pr)
        again_s = time.perf_counter() - t0
        free = steer(replace(pr, chance_constraints=()))
        ref, ref_s, ref_it = chance_steering_sdp(pr, free)
        rows.append(
            [
                name,
                f"{pr.n}×{pr.steps}",
                cold_s,
                again_s,
                again.covariance.iterations,
                cold.converged,
                f"{(cold.cost - free.cost) / free.cost:+.3%}",
                f"{min(m.min() for m in cold.chance_margins):.2e}",
                f"{ref_s:.3f} ({ref_it} it.)",
                f"{(cold.cost - ref) / ref:+.2e}",
            ]
        )
        print(" | ".join(map(str, rows[-1])), flush=True)
    print()
    print(
        table(
            [
                "case",
                "n×N",
                "cold s",
                "repeat s",
                "iterations",
                "converged",
                "cost over unconstrained",
                "least margin",
                "relaxation s",
                "vs relaxation",
            ],
            rows,
        )
    )


if __name__ == "__main__":
    main()
