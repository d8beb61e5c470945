"""Density steering end to end over HTTP, with POT's LP alone and covariance steering beside it.

    python bench/density_steering.py [--samples 1000] [--steps 50] [--repeats 3]

One run prints, for each case, the service's wall time (request to parsed answer, median of the
repeats) next to its reference measured in the same run: ``samples`` (n → n samples in d = 2
over N steps) beside ``ot.emd2`` called directly on the same reduced cost matrix; ``gaussians``
(d = 6, N = 100) beside ``POST /v1/control/covariance-steering`` on the same problem with an
exact terminal covariance (the same optimum, found by its dual Newton method). Goals (issue
31): samples 1000 → 1000 over 50 steps ≤ 3 s, Gaussians d = 6, N = 100 ≤ 0.2 s.
"""

from __future__ import annotations

import argparse
import statistics
import time

import httpx
import numpy as np
import ot
from _harness import machine, served, table


def timed(fn, repeats: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def reduced_cost(A: np.ndarray, B: np.ndarray, N: int, x0: np.ndarray, xN: np.ndarray) -> np.ndarray:
    d = A.shape[0]
    Phi, G = np.eye(d), np.zeros((d, d))
    for _ in range(N):
        G = A @ G @ A.T + B @ B.T
        Phi = A @ Phi
    W = np.linalg.inv(G)
    gap = xN[None] - (x0 @ Phi.T)[:, None]
    return np.einsum("ija,ab,ijb->ij", gap, W, gap)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    print(f"machine: {machine()}")
    rng = np.random.default_rng(0)
    rows = []
    with served(workers=2) as url, httpx.Client(base_url=url, timeout=600) as c:
        A = np.array([[1.0, 0.05], [0.0, 1.0]])
        B = np.array([[0.0], [0.05]])
        n, N = args.samples, args.steps
        x0 = rng.normal(size=(n, 2))
        xN = rng.normal(size=(n, 2)) * 0.4 + [2.0, 0.0]
        body = {
            "system": {"A": A.tolist(), "B": B.tolist()},
            "steps": N,
            "initial": {"kind": "samples", "points": x0.tolist()},
            "target": {"kind": "samples", "points": xN.tolist()},
        }

        def steer():
            r = c.post("/v1/control/density-steering", json=body)
            r.raise_for_status()
            return r.json()

        steer()  # warm
        t_service, out = timed(steer, args.repeats)
        w = np.full(n, 1 / n)
        t_lp, lp = timed(lambda: ot.emd2(w, w, reduced_cost(A, B, N, x0, xN), numItermax=10**8), args.repeats)
        assert abs(out["cost"] - lp) <= 1e-6 * lp, (out["cost"], lp)
        rows.append(
            [f"samples {n} → {n}, d = 2, N = {N}", f"{t_service:.3f}", "ot.emd2 on the reduced cost", f"{t_lp:.3f}"]
        )

        d, N = 6, 100
        Ad = np.eye(d) + 0.01 * rng.normal(size=(d, d))
        Bd = 0.1 * rng.normal(size=(d, 3))
        X, Y = rng.normal(size=(d, d)), rng.normal(size=(d, d))
        g0 = {"kind": "gaussian", "mean": rng.normal(size=d).tolist(), "cov": (X @ X.T + np.eye(d)).tolist()}
        g1 = {"kind": "gaussian", "mean": np.zeros(d).tolist(), "cov": (0.1 * Y @ Y.T + 0.1 * np.eye(d)).tolist()}
        gbody = {"system": {"A": Ad.tolist(), "B": Bd.tolist()}, "steps": N, "initial": g0, "target": g1}

        def post(path, payload):
            r = c.post(path, json=payload)
            r.raise_for_status()
            return r.json()

        post("/v1/control/density-steering", gbody)
        t_ds, ds = timed(lambda: post("/v1/control/density-steering", gbody), args.repeats)
        cs_body = {**gbody, "terminal": "exact", "method": "dual"}
        post("/v1/control/covariance-steering", cs_body)
        t_cs, cs = timed(lambda: post("/v1/control/covariance-steering", cs_body), args.repeats)
        assert abs(ds["cost"] - cs["cost"]) <= 1e-6 * cs["cost"], (ds["cost"], cs["cost"])
        rows.append(
            [f"gaussians d = {d}, N = {N}", f"{t_ds:.3f}", "covariance steering (dual), same problem", f"{t_cs:.3f}"]
        )
    print(table(["case", "service s", "reference", "reference s"], rows))


if __name__ == "__main__":
    main()
