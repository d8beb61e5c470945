"""Density steering end to end over HTTP, with POT's LP alone and covariance steering beside it.

    python bench/density_steering.py [--samples 1000] [--steps 50] [--repeats 3] [--thin]

One run prints, for each case, the service's wall time (request to parsed answer, median of the
repeats) next to its reference measured in the same run: ``samples`` (n → n samples in d = 2
over N steps) beside ``ot.emd2`` called directly on the same reduced cost matrix; ``gaussians``
(d = 6, N = 100) beside ``POST /v1/control/covariance-steering`` on the same problem with an
exact terminal covariance (the same optimum, found by its dual Newton method); ``grid`` (one
bump onto two on 128², N = 50, the static engine in reduced coordinates, the feedback returned as
base64 float32 arrays) beside ``POST /v1/brenier-map`` (``static``) on the same pair, with the
W₂ from a closed loop of 2000 fresh draws to a target draw next to a fresh draw's. Goals (issue
31): samples 1000 → 1000 over 50 steps ≤ 3 s, a 128² grid pair over 50 steps ≤ 5 s, Gaussians
d = 6, N = 100 ≤ 0.2 s.

``--thin``: only the grid cases whose targets are thin or split (issue 44), in-process
(``steer_grid``), on 48² over [−2, 2]², N = 10: two bumps onto an elliptic ring through a double
integrator with one input, and one bump onto two far apart (B = dt·I); per case and coupling
(``lp``, ``static``) its seconds, cost, and the closed loop's W² from 2000 fresh draws to a target
draw against a fresh draw's (the floor), means over 10 target draws (on the split target a draw's
share of each bump varies, and with it the floor, several-fold). Goal: within 2× the floor.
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
    ap.add_argument("--grid", type=int, default=128, help="cells per axis of the grid case")
    ap.add_argument("--thin", action="store_true", help="only the thin and split grid targets, in-process")
    args = ap.parse_args()
    print(f"machine: {machine()}")
    if args.thin:
        print(thin_rows())
        return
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
        rows += grid_rows(c, args.repeats, args.grid, args.steps)
    print(table(["case", "service s", "reference", "reference s"], rows))


def bumps(n: int, centres, sd: float) -> np.ndarray:
    ax = -2.0 + (np.arange(n) + 0.5) * 4.0 / n
    X, Y = np.meshgrid(ax, ax, indexing="ij")
    return sum(np.exp(-((X - a) ** 2 + (Y - b) ** 2) / (2 * sd**2)) for a, b in centres)


def draw(rng: np.random.Generator, v: np.ndarray, k: int) -> np.ndarray:
    """k fresh draws of the cell values ``v`` on [−2, 2]² (as :func:`bumps`): a cell by its mass,
    then uniform in it."""
    cell = rng.choice(v.size, size=k, p=(v / v.sum()).ravel())
    idx = np.stack(np.unravel_index(cell, v.shape), axis=1)
    return -2.0 + (idx + rng.random((k, 2))) * (4.0 / np.asarray(v.shape))


def decode(a) -> np.ndarray:
    import base64

    dtype = {"float32": "<f4", "float64": "<f8"}[a["dtype"]]
    return np.frombuffer(base64.b64decode(a["data"]), dtype=dtype).reshape(a["shape"])


def grid_rows(c: httpx.Client, repeats: int, n: int, N: int) -> list[list[str]]:
    from scipy.interpolate import RegularGridInterpolator

    grid = {"lower": [-2.0, -2.0], "upper": [2.0, 2.0], "shape": [n, n]}
    v0, v1 = bumps(n, [(-1.0, 0.0)], 0.35), bumps(n, [(0.8, 0.4), (0.8, -0.4)], 0.35)
    dt = 1.0 / N
    A, B = np.array([[1.0, dt], [0.0, 1.0]]), np.eye(2) * dt
    body = {
        "system": {"A": A.tolist(), "B": B.tolist()},
        "steps": N,
        "initial": {"kind": "grid", "grid": grid, "values": v0.tolist()},
        "target": {"kind": "grid", "grid": grid, "values": v1.tolist()},
    }

    def steer():
        r = c.post("/v1/control/density-steering?arrays=base64_float32", json=body)
        r.raise_for_status()
        return r.json()

    def brenier():
        r = c.post(
            "/v1/brenier-map?arrays=base64_float32",
            json={"source": body["initial"], "target": body["target"], "method": "static"},
        )
        r.raise_for_status()
        return r.json()

    steer()
    t_steer, out = timed(steer, repeats)
    brenier()
    t_map, _ = timed(brenier, repeats)
    # the closed loop from fresh draws, the feedback multilinear between the centres
    g = out["policy"]["grid"]
    axes = [
        lo + (np.arange(k) + 0.5) * (hi - lo) / k for lo, hi, k in zip(g["lower"], g["upper"], g["shape"], strict=True)
    ]
    lo, hi = [a[0] for a in axes], [a[-1] for a in axes]
    controls = [decode(u) for u in out["policy"]["controls"]]
    rng = np.random.default_rng(1)

    x = draw(rng, v0, 2000)
    for k in range(N):
        xc = np.clip(x, lo, hi)
        u = np.stack([RegularGridInterpolator(axes, controls[k][a])(xc) for a in range(len(controls[k]))], axis=1)
        x = x @ A.T + u @ B.T
    y, fresh = draw(rng, v1, 2000), draw(rng, v1, 2000)
    w_loop, w_fresh = (float(np.sqrt(ot.emd2([], [], ot.dist(p, y)))) for p in (x, fresh))
    return [
        [
            f"grid {n}² → {n}², N = {N} ({out['method']})",
            f"{t_steer:.3f}",
            "POST /v1/brenier-map static",
            f"{t_map:.3f}",
        ],
        [f"  closed loop W₂ to a target draw: {w_loop:.4f}", "", "a fresh draw's", f"{w_fresh:.4f}"],
    ]


def thin_rows() -> str:
    from ocp.control.density_steering import discrete_reach, steer_grid
    from ocp.control.feedback import LinearSystem
    from ocp.core.grid import Grid, GridDensity

    n, N = 48, 10
    dt = 1.0 / N
    grid = Grid((-2.0, -2.0), (2.0, 2.0), (n, n))
    ax = -2.0 + (np.arange(n) + 0.5) * 4.0 / n
    X, Y = np.meshgrid(ax, ax, indexing="ij")
    A = np.array([[1.0, dt], [0.0, 1.0]])
    ring = np.exp(-((np.sqrt((X / 1.2) ** 2 + (Y / 0.8) ** 2) - 1.0) ** 2) / (2 * 0.06**2))
    cases = [
        (
            "two bumps → elliptic ring",
            np.array([[0.5 * dt * dt], [dt]]),
            bumps(n, [(-1.0, 0.6), (-1.0, -0.6)], 0.25),
            ring,
        ),
        (
            "one bump → two far apart",
            np.eye(2) * dt,
            bumps(n, [(-1.2, 0.0)], 0.3),
            bumps(n, [(1.0, 1.2), (1.0, -1.2)], 0.15),
        ),
    ]
    rng = np.random.default_rng(1)

    rows = []
    for name, B, v0, v1 in cases:
        reach = discrete_reach([LinearSystem(A, B)] * N, np.eye(B.shape[1]))
        for method in ("lp", "static"):
            t0 = time.perf_counter()
            result = steer_grid(reach, GridDensity.normalised(grid, v0), GridDensity.normalised(grid, v1), method)
            seconds = time.perf_counter() - t0
            x = draw(rng, v0, 2000)
            for k in range(N):
                x = x @ A.T + result.policy.controls_at(k, x) @ B.T
            loop, floor = [], []
            for _ in range(10):
                y, fresh = draw(rng, v1, 2000), draw(rng, v1, 2000)
                loop.append(ot.emd2([], [], ot.dist(x, y)))
                floor.append(ot.emd2([], [], ot.dist(fresh, y)))
            ratio = np.mean(loop) / np.mean(floor)
            rows.append(
                [
                    name,
                    method,
                    f"{seconds:.2f}",
                    f"{result.cost:.4f}",
                    f"{np.mean(loop):.5f}",
                    f"{np.mean(floor):.5f}",
                    f"{ratio:.2f}",
                ]
            )
            print(" | ".join(rows[-1]), flush=True)
    return table(
        ["case (48², N = 10)", "coupling", "seconds", "cost", "closed loop W²", "fresh-draw W²", "ratio"], rows
    )


if __name__ == "__main__":
    main()
