"""Problem 1.3 on a grid, end to end: ``POST /v1/models/refine`` against a served densitrack.

    python bench/refine.py

The case: states x ~ N(0, diag(0.3², 0.4²)), the model's output h(x) = (x₁ + 0.3x₂², x₂), the
measured output h sheared and shifted (2000 samples each, rasterised by a Gaussian kernel), on
[−3.5, 6] × [−3.5, 3.5] at 64² (non-square cells), for each grid method: the seconds of the whole
request (median of 5, after one to warm the workers), the solve's own, W₂ before and after the
refinement. The exact LP between the 4096 cell masses is the reference of ``distance_after``'s
kind (``lp`` itself).
"""

from __future__ import annotations

import statistics
import time

import httpx
import numpy as np
from _harness import machine, served, table


def body(method: str) -> dict:
    r = np.random.default_rng(1)
    cov, n = np.diag([0.3**2, 0.4**2]), 2000
    shear, shift = np.array([[1.0, 0.4], [0.0, 1.0]]), np.array([0.5, -0.3])

    def h(x):
        return np.stack([x[:, 0] + 0.3 * x[:, 1] ** 2, x[:, 1]], axis=1)

    predicted, measured = (
        h(r.multivariate_normal([0, 0], cov, n)),
        h(r.multivariate_normal([0, 0], cov, n)) @ shear.T + shift,
    )
    return {
        "prediction": {"kind": "samples", "points": predicted.tolist()},
        "measurement": {"kind": "samples", "points": measured.tolist()},
        "output_map": {"kind": "expression", "states": ["x1", "x2"], "outputs": ["x1 + 0.3*x2**2", "x2"]},
        "method": method,
        "grid": {"lower": [-3.5, -3.5], "upper": [6.0, 3.5], "shape": [64, 64]},
        "rasterise": "kernel",
        "steps": [0.0, 1.0],
    }


def main() -> None:
    print(f"machine: {machine()}")
    rows = []
    with served() as url, httpx.Client(base_url=url, timeout=600) as c:
        for method in ("static", "lp"):
            payload = body(method)
            c.post("/v1/models/refine", json=payload)
            seconds, out = [], None
            for _ in range(5):
                t0 = time.perf_counter()
                r = c.post("/v1/models/refine", json=payload)
                seconds.append(time.perf_counter() - t0)
                assert r.status_code == 200, r.text
                out = r.json()
            assert out is not None
            solve = (out.get("convergence") or {}).get("seconds")
            rows.append(
                [
                    method,
                    f"{statistics.median(seconds):.2f}",
                    "—" if solve is None else f"{solve:.3f}",
                    f"{out['distance_before']:.4f}",
                    f"{out['distance_after']:.4f}",
                ]
            )
            print(" | ".join(rows[-1]), flush=True)
    print()
    print(table(["method", "seconds, end to end", "solve seconds", "W₂ before", "W₂ after"], rows))


if __name__ == "__main__":
    main()
