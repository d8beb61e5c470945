"""The paper's Duffing example (Halder & Bhattacharya, Section IV) against a running service.

    densitrack serve &                         # or any deployment
    python examples/duffing.py [--url http://127.0.0.1:8000] [--grid 64] [--out docs/figures]

1. ``/v1/models/propagate``: 500 samples of U([−2, 2]²) through the Duffing oscillator
   ẋ₁ = x₂, ẋ₂ = −αx₁³ − βx₁ − δx₂ (α = 1, β = −1, δ = 0.5) with their exact PDF values,
   at t_j = j/2, j = 1 … 10 — the paper's coloured scattered data.
2. identify, as a job (``POST /v1/jobs``, its progress printed while it runs): per horizon
   [t_j, t_{j+1}) the Benamou–Brenier geodesic between the gridded η_j and η_{j+1}, its
   frames and velocity field v_j(x, t).
3. ``/v1/models/simulate``: the samples at t_1 pushed through the identified model, named by
   its job id (``model_job``: the model does not travel back).
4. ``/v1/wasserstein``: W(η₁, η(t)) along the true flow, beside the geodesic's s·W (a table).

Every step runs as a job; the pictures are the service's own figures of those jobs
(``GET /v1/jobs/{id}/figure``): duffing_data.png, duffing_identify.png and duffing_simulate.png.
It prints a summary table, with W along the true flow beside the geodesic's s·W.
"""

from __future__ import annotations

import argparse
import json
import urllib.request
from pathlib import Path

import numpy as np

DUFFING = {
    "kind": "ode",
    "states": ["x1", "x2"],
    "parameters": {"alpha": 1.0, "beta": -1.0, "delta": 0.5},
    "rhs": ["x2", "-alpha*x1**3 - beta*x1 - delta*x2"],
}
BOX = {"kind": "uniform", "lower": [-2.0, -2.0], "upper": [2.0, 2.0]}


def post(url: str, path: str, body: dict, timeout: float = 600) -> dict:
    req = urllib.request.Request(
        url + path, data=json.dumps(body).encode(), headers={"content-type": "application/json"}
    )
    with urllib.request.urlopen(req, timeout=timeout) as r:
        return json.load(r)


def get(url: str, path: str, timeout: float = 600) -> dict:
    with urllib.request.urlopen(url + path, timeout=timeout) as r:
        return json.load(r)


def run_job(url: str, kind: str, request: dict, poll: float = 5.0) -> tuple[str, dict]:
    """Submit a job, print its progress until it ends; its id and result."""
    job = post(url, "/v1/jobs", {"kind": kind, "request": request})
    while job["state"] in ("queued", "running"):
        job = get(url, f"/v1/jobs/{job['id']}?wait={poll}")  # long polling
        p = job.get("progress") or {}
        if job["state"] == "running" and p.get("iteration"):
            print(
                f"  {kind} job {job['id'][:8]}: {p['elapsed']:.0f} s, horizon {p.get('part', 0) + 1}, "
                f"iteration {p['iteration']}, W² {p.get('objective', float('nan')):.4g}",
                flush=True,
            )
    if job["state"] != "succeeded":
        raise RuntimeError(f"{kind} job {job['id']} ended {job['state']}: {job.get('error')}")
    return job["id"], get(url, f"/v1/jobs/{job['id']}/result")


def figure(url: str, job_id: str, path: Path, width: int = 1400, height: int = 700) -> None:
    """The service's figure of a job's result, saved as PNG."""
    with urllib.request.urlopen(f"{url}/v1/jobs/{job_id}/figure?width={width}&height={height}", timeout=600) as r:
        path.write_bytes(r.read())


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser()
    ap.add_argument("--url", default="http://127.0.0.1:8000")
    ap.add_argument("--grid", type=int, default=64, help="cells per axis of the grid on [−3, 3]²")
    ap.add_argument("--time-steps", type=int, default=32)
    ap.add_argument("--out", default="docs/figures")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    # 1. the coloured scattered data
    times = [0.5 * j for j in range(1, 11)]
    data_job, data = run_job(
        args.url, "propagate", {"system": DUFFING, "initial": BOX, "count": 500, "seed": 0, "times": times}
    )
    snaps = data["times"]
    figure(args.url, data_job, out / "duffing_data.png")

    # 2. identify
    n = args.grid
    grid = {"lower": [-3.0, -3.0], "upper": [3.0, 3.0], "shape": [n, n]}
    observations = [
        {"time": s["time"], "density": {"kind": "samples", "points": s["points"], "density": s["density"]}}
        for s in snaps
    ]
    job_id, model = run_job(
        args.url,
        "identify",
        {"observations": observations, "grid": grid, "time_steps": args.time_steps, "frames_per_horizon": 7},
    )
    figure(args.url, job_id, out / "duffing_identify.png", height=1000)

    # 3. simulate: the samples at t1 pushed through the identified model to t2 … t10; the service
    # has the model (the identify job's result), so it is named, not sent back
    sim_job, sim = run_job(
        args.url,
        "simulate",
        {"model_job": job_id, "points": snaps[0]["points"], "t0": times[0], "times": times[1:]},
    )
    figure(args.url, sim_job, out / "duffing_simulate.png")

    # 4. W(η1, η(t)) along the true flow vs the geodesic's s·W, t in [t1, t2]
    fine = np.linspace(times[0], times[1], 11)
    true = post(
        args.url,
        "/v1/models/propagate",
        {"system": DUFFING, "initial": BOX, "count": 500, "seed": 0, "times": fine.tolist()},
    )["times"]
    start = {"kind": "samples", "points": snaps[0]["points"]}
    along = [
        post(args.url, "/v1/wasserstein", {"source": start, "target": {"kind": "samples", "points": s["points"]}})[
            "distance"
        ]
        for s in true
    ]
    w12 = float(np.sqrt(model["horizons"][0]["squared_distance"]))

    summary = {
        "horizons": [
            (h["start"], h["end"], h["squared_distance"], h["convergence"]["converged"]) for h in model["horizons"]
        ],
        "simulated": len(sim["times"]),
        "w_along_flow": along,
    }
    print(f"{'horizon':>14} {'W² (BB)':>10} converged")
    for a, b, w2, ok in summary["horizons"]:
        print(f"[{a:4.1f}, {b:4.1f}) {w2:10.5f} {ok}")
    print("\n    s  W(η1, η(t)) true flow   s·W samples   s·W grid (BB)")
    for si, w in zip((fine - fine[0]) / (fine[-1] - fine[0]), along, strict=True):
        print(f"{si:5.1f}  {w:20.4f}  {si * along[-1]:12.4f}  {si * w12:14.4f}")
    print(f"figures in {out}/")
    return summary


if __name__ == "__main__":
    main()
