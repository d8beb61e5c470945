"""Problem 1.2 on the paper's Duffing data: how well the identified model does, per horizon.

    python bench/identify_accuracy.py [--grid 64] [--time-steps 32] [--frames 9] [--counts 500,4000]
                                  [--rasterise auto|interpolate|bin|kernel]

One table from one run, for each sample count: the Duffing observations (``count`` samples of
U([−2, 2]²), PDF values by Liouville, t_j = j/2, j = 1 … 10, seed 0) from
``/v1/models/propagate``; the model from ``/v1/models/identify`` (a job, 2 workers); then per
horizon [t_j, t_{j+1}]:

* W² — the reported squared distance — against the exact LP (POT ``ot.emd2``) of the two
  gridded observations the service solved between (its frames s = 0 and 1) on the cell
  centres: issue 3's "to 1 %";
* pushed — the samples at t_j taken through the model by ``/v1/models/simulate`` — against
  the samples at t_{j+1}: W²(pushed, samples at t_{j+1}) / W², issue 3's "below 25 %";
* the sampling noise at this count, for scale: W² between the samples at t_{j+1} and an
  independent draw of as many, over W² — a second sample of the *same* density is this far
  away. It is itself noisy (on [t6, t7] at 500 samples, 8 draws gave 0.83 … 1.62), so
  ``--fresh N`` draws N of them (seeds 1 … N) and the table gives their mean and range; the
  model is as good as the sampling noise allows when "pushed" is within 25 % of the mean.
  (The pushed samples can come closer only where the transport map follows the true flow
  particle by particle; the Duffing flow rotates, an optimal map does not.)

With ``--exact N``, the horizon's true W²(η_j, η_{j+1}), independent of any samples: the
exact densities at the cell centres of an N² grid — the flow's characteristics traced back
to t = 0 (classical RK4, dt = 0.01), ρ(x, t) = ρ₀(Φ₋ₜ(x)) e^{δt} since div f = −δ — and
W² between them by the static engine. (An LP between samples is no such reference: between
the same particles at t_j and t_{j+1} it lies above the true W² by +21 … +29 % at 3000
samples and +4 … +18 % at 6000 on these horizons.)

With ``--subcell``, a second reference for the gridded pair: the same LP with each cell's mass
spread evenly over k² points inside it, for the two finest k, k + 1 the LP's size allows
(k = 2, 3 on the wide early horizons, up to 4, 5 on the late ones), extrapolated in 1/k² (the
error of k² sub-points falls as 1/k² here: on [t7, t8] at 500 samples k = 2, 3, 4, 6 gave
0.006265, 0.005845, 0.005706, 0.005611; extrapolated from k = 2, 3 0.005509, from 3, 4
0.005527, from 4, 6 0.005535 — the coarse pair's extrapolation is 0.5 % low) — the W² of the two
gridded observations as piecewise-constant densities, which the cell-centre LP overestimates
where mass moves by less than a cell.

Empirical W² are exact LPs on uniform weights.
"""

from __future__ import annotations

import argparse
import itertools
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import httpx
import numpy as np
import ot
from _harness import duffing_observations, machine, served, table

TIMES = [0.5 * j for j in range(1, 11)]


def empirical(p: np.ndarray, q: np.ndarray) -> float:
    u, v = np.full(len(p), 1 / len(p)), np.full(len(q), 1 / len(q))
    return float(ot.emd2(u, v, ot.dist(p, q), numItermax=10**8))


SUBCELL_POINTS = 5000  # sub-points per side beyond which the finer pair is not tried (k = 2, 3 always is)


def subcell_lp(a: np.ndarray, x: np.ndarray, b: np.ndarray, y: np.ndarray, spacing: float) -> float:
    """The LP between (weights, cell centres) pairs with every cell as k² equal points, for the
    finest k, k + 1 (k ≥ 2) with at most ``SUBCELL_POINTS`` points a side, extrapolated in 1/k²
    to the piecewise-constant densities' W²."""
    cells = max(len(a), len(b))
    k = 2
    while (k + 2) ** 2 * cells <= SUBCELL_POINTS:
        k += 1
    values = []
    for m in (k, k + 1):
        offsets = ((np.arange(m) + 0.5) / m - 0.5) * spacing
        sub = np.stack(np.meshgrid(offsets, offsets, indexing="ij"), -1).reshape(-1, 2)
        spread = [(np.repeat(w / m**2, m * m), (c[:, None, :] + sub[None]).reshape(-1, 2)) for w, c in ((a, x), (b, y))]
        (u, p), (v, q) = spread
        values.append(float(ot.emd2(u, v, ot.dist(p, q), numItermax=10**9)))
    return ((k + 1) ** 2 * values[1] - k**2 * values[0]) / ((k + 1) ** 2 - k**2)


def exact_duffing(n: int, times: list[float]) -> list[np.ndarray]:
    """The exact Duffing densities (U([−2, 2]²) at t = 0) at the centres of the n² grid on
    [−3, 3]², by backward characteristics (see the module docstring)."""
    from service.endpoints.modelling import DUFFING

    p = DUFFING["parameters"]
    alpha, beta, delta = p["alpha"], p["beta"], p["delta"]

    def f(x1, x2):
        return x2, -alpha * x1**3 - beta * x1 - delta * x2

    axis = np.linspace(-3.0, 3.0, n + 1)
    c = 0.5 * (axis[1:] + axis[:-1])
    out = []
    for t in times:
        x1, x2 = np.meshgrid(c, c, indexing="ij")
        steps = round(t / 0.01)
        h = -t / steps
        for _ in range(steps):
            a1, a2 = f(x1, x2)
            b1, b2 = f(x1 + 0.5 * h * a1, x2 + 0.5 * h * a2)
            c1, c2 = f(x1 + 0.5 * h * b1, x2 + 0.5 * h * b2)
            d1, d2 = f(x1 + h * c1, x2 + h * c2)
            x1 = x1 + h / 6 * (a1 + 2 * b1 + 2 * c1 + d1)
            x2 = x2 + h / 6 * (a2 + 2 * b2 + 2 * c2 + d2)
        out.append(((np.abs(x1) <= 2) & (np.abs(x2) <= 2)) * np.exp(delta * t) / 16.0)
    return out


def exact_w2(n: int, times: list[float]) -> list[float]:
    from ocp.core.grid import Grid
    from ocp.static import StaticSolver, StaticTransportProblem

    grid = Grid((-3.0, -3.0), (3.0, 3.0), (n, n))
    rho = exact_duffing(n, times)
    return [StaticSolver()(StaticTransportProblem(grid, a, b)).squared_distance for a, b in itertools.pairwise(rho)]


def gridded(frame: dict, centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(weights, cell centres) of a frame's density where it is positive."""
    a = np.asarray(frame["density"]).ravel()
    keep = a > 0
    return a[keep] / a[keep].sum(), centres[keep]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--grid", type=int, default=64)
    ap.add_argument("--time-steps", type=int, default=32)
    ap.add_argument(
        "--frames",
        type=int,
        default=9,
        help="frames per horizon: the model simulate integrates (v between frames is linear in t)",
    )
    ap.add_argument("--counts", default="500,4000")
    ap.add_argument("--rasterise", default="auto", help="how identify puts the samples on the grid")
    ap.add_argument("--method", default="proximal", help="proximal | static | ipopt")
    ap.add_argument(
        "--reference",
        type=int,
        default=0,
        help="also W² of the exact LP between this many samples of "
        "η_j and of η_{j+1} (a sample estimate of the horizon's W², independent of any grid)",
    )
    ap.add_argument("--fresh", type=int, default=8, help="independent draws of the next observation, for the noise")
    ap.add_argument("--exact", type=int, default=0, help="also the true W² from the exact densities on this grid")
    ap.add_argument(
        "--subcell",
        action="store_true",
        help="also the LP with cells as 2² and 3² points, extrapolated (minutes per horizon on the early, wide ones)",
    )
    args = ap.parse_args()
    print(f"machine: {machine()}")
    n = args.grid
    axis = np.linspace(-3.0, 3.0, n + 1)
    c = 0.5 * (axis[1:] + axis[:-1])
    centres = np.stack(np.meshgrid(c, c, indexing="ij"), -1).reshape(-1, 2)
    rows = []
    exact = exact_w2(args.exact, TIMES) if args.exact else None

    def exact_cols(j: int, w2: float) -> list[str]:
        return [] if exact is None else [f"{exact[j]:.5f}", f"{100 * (w2 / exact[j] - 1):+.1f} %"]

    with (
        served(workers=2, DENSITRACK_MAX_BODY_BYTES=64 * 2**20, DENSITRACK_JOB_TIME_LIMIT=3600) as url,
        httpx.Client(base_url=url, timeout=3600) as client,
    ):
        for count in [int(k) for k in args.counts.split(",")]:
            snaps = duffing_observations(client, count, seed=0, times=TIMES)
            fresh = [duffing_observations(client, count, seed=k, times=TIMES) for k in range(1, args.fresh + 1)]
            request = {
                "observations": [
                    {"time": s["time"], "density": {"kind": "samples", "points": s["points"], "density": s["density"]}}
                    for s in snaps
                ],
                "grid": {"lower": [-3.0, -3.0], "upper": [3.0, 3.0], "shape": [n, n]},
                "time_steps": args.time_steps,
                "frames_per_horizon": args.frames,
                "rasterise": args.rasterise,
                "method": args.method,
            }
            big = duffing_observations(client, args.reference, seed=2, times=TIMES) if args.reference else None
            t0 = time.perf_counter()
            job = client.post("/v1/jobs", json={"kind": "identify", "request": request}).json()["id"]
            while (state := client.get(f"/v1/jobs/{job}?wait=30").json()["state"]) in ("queued", "running"):
                pass
            if state != "succeeded":
                raise RuntimeError(f"identify job {state}")
            wall = time.perf_counter() - t0
            horizons = client.get(f"/v1/jobs/{job}/result").json()["horizons"]
            for j, h in enumerate(horizons):
                sim = client.post(
                    "/v1/models/simulate",
                    json={"model_job": job, "points": snaps[j]["points"], "t0": TIMES[j], "times": [TIMES[j + 1]]},
                ).json()
                target = np.asarray(snaps[j + 1]["points"])
                pushed = empirical(np.asarray(sim["times"][0]["points"]), target)
                floors = (
                    np.array([empirical(np.asarray(f[j + 1]["points"]), target) for f in fresh]) / h["squared_distance"]
                )
                (a, x), (b, y) = gridded(h["frames"][0], centres), gridded(h["frames"][-1], centres)
                lp = float(ot.emd2(a, b, ot.dist(x, y), numItermax=10**8))
                w2 = h["squared_distance"]
                sub = (
                    []
                    if not args.subcell
                    else [f"{(pc := subcell_lp(a, x, b, y, axis[1] - axis[0])):.5f}", f"{100 * (w2 / pc - 1):+.1f} %"]
                )
                ref = []
                if big is not None:
                    p, q = np.asarray(big[j]["points"]), np.asarray(big[j + 1]["points"])
                    est = float(
                        ot.emd2(
                            np.full(len(p), 1 / len(p)), np.full(len(q), 1 / len(q)), ot.dist(p, q), numItermax=10**8
                        )
                    )
                    ref = [f"{est:.5f}", f"{100 * (w2 / est - 1):+.1f} %"]
                rows.append(
                    [
                        args.method,
                        count,
                        args.rasterise,
                        f"{n}²×{args.time_steps}",
                        args.frames,
                        f"[t{j + 1}, t{j + 2}]",
                        f"{w2:.5f}",
                        f"{lp:.5f}",
                        f"{100 * (w2 / lp - 1):+.1f} %",
                        *sub,
                        *ref,
                        *exact_cols(j, w2),
                        f"{pushed / w2:.2f}",
                        f"{floors.mean():.2f} ({floors.min():.2f}–{floors.max():.2f})",
                        f"{pushed / w2 / floors.mean():.2f}",
                        h["convergence"]["iterations"],
                    ]
                )
                print(" | ".join(map(str, rows[-1])), flush=True)
            print(f"{count} samples: identify {wall:.1f} s with 2 workers", flush=True)
    print()
    subcell = ["piecewise-constant LP", "W² vs it"] if args.subcell else []
    reference = [f"W² of {args.reference} samples", "W² vs it"] if args.reference else []
    print(
        table(
            [
                "method",
                "samples",
                "rasterise",
                "grid×T",
                "frames",
                "horizon",
                "W²",
                "LP of the gridded pair",
                "W² vs LP",
                *subcell,
                *reference,
                *([f"exact W² ({args.exact}²)", "W² vs it"] if exact is not None else []),
                "pushed / W²",
                f"fresh draw / W² (mean of {args.fresh}, range)",
                "pushed / fresh",
                "iterations",
            ],
            rows,
        )
    )


if __name__ == "__main__":
    main()
