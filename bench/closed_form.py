"""Closed-form endpoints under HTTP load, and exact sample W₂ beside a direct POT call.

    python bench/closed_form.py [--requests 3000] [--concurrency 16]

One run prints: requests/s and p50/p99 latency for /healthz (the floor of the HTTP stack)
and Gaussian W₂ at d = 2 and d = 10 under the same load; then the service's wall time for
exact W₂ between 2000 and 2000 weighted samples (d = 2) beside ``ot.emd2`` called directly
on the same arrays (cost matrix included). Goals: Gaussian W₂ throughput ≥ 0.5× /healthz;
sample W₂ within 1.3× of direct POT.
"""

from __future__ import annotations

import argparse
import time

import httpx
import numpy as np
import ot
from _harness import load, load_generator, machine, served, table


def gaussian_body(d: int, seed: int) -> dict:
    r = np.random.default_rng(seed)

    def g():
        X = r.normal(size=(d, d))
        return {"kind": "gaussian", "mean": r.normal(size=d).tolist(), "cov": (X @ X.T + 0.1 * np.eye(d)).tolist()}

    return {"source": g(), "target": g()}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--requests", type=int, default=3000)
    ap.add_argument("--concurrency", type=int, default=16)
    ap.add_argument("--samples", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    print(f"machine: {machine()}")
    rows = []
    with served(workers=2) as url:
        cases = [("GET /healthz", "GET", "/healthz", None)] + [
            (f"POST /v1/wasserstein gaussian d={d}", "POST", "/v1/wasserstein", gaussian_body(d, d)) for d in (2, 10)
        ]
        load(url, "GET", "/healthz", total=300, concurrency=args.concurrency, seconds=2)  # warm up
        results = {}
        for name, method, path, body in cases:
            res = load(url, method, path, body, total=args.requests, concurrency=args.concurrency)
            assert set(res["statuses"]) == {200}, res["statuses"]
            results[name] = res
            rows.append(
                [
                    name,
                    res["requests"],
                    res["rps"],
                    res["p50_ms"],
                    res["p99_ms"],
                    res["rps"] / results["GET /healthz"]["rps"],
                ]
            )
        print(f"\nHTTP load by {load_generator()}: {args.concurrency} concurrent connections, 2 solver workers")
        print(table(["endpoint", "requests", "req/s", "p50 ms", "p99 ms", "× healthz req/s"], rows))

        r = np.random.default_rng(0)
        n = args.samples
        x, y = r.normal(size=(n, 2)), r.normal(size=(n, 2)) * 1.3 + 0.5
        a, b = r.random(n) + 0.01, r.random(n) + 0.01
        a, b = a / a.sum(), b / b.sum()
        body = {
            "source": {"kind": "samples", "points": x.tolist(), "weights": a.tolist()},
            "target": {"kind": "samples", "points": y.tolist(), "weights": b.tolist()},
        }
        service, direct, values = [], [], []
        with httpx.Client(base_url=url, timeout=300) as client:
            client.post("/v1/wasserstein", json=body)  # warm
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                out = client.post("/v1/wasserstein", json=body).json()
                service.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                ref = ot.emd2(a, b, ot.dist(x, y), numItermax=10**8)
                direct.append(time.perf_counter() - t0)
                values.append((out["squared_distance"], ref))
        s_med, d_med = float(np.median(service)), float(np.median(direct))
        rel = max(abs(v - ref) / ref for v, ref in values)
        print(f"\nexact W₂, {n} vs {n} weighted samples in 2-D (median of {args.repeats})")
        print(
            table(
                ["path", "seconds", "ratio", "max rel. diff of W₂²"],
                [
                    ["service over HTTP (JSON, validation, worker)", s_med, s_med / d_med, rel],
                    ["direct ot.emd2(a, b, ot.dist(x, y))", d_med, 1.0, 0.0],
                ],
            )
        )


if __name__ == "__main__":
    main()
