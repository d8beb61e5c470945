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
4. ``/v1/wasserstein``: W(η₁, η(t)) along the true flow, beside the geodesic's s·W.

Writes duffing_data.png, duffing_t1_t2.png, duffing_t8_t9.png and
duffing_transport_compare.png (needs matplotlib: ``pip install 'densitrack[plots]'``) and
prints a summary table.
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


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser()
    ap.add_argument("--url", default="http://127.0.0.1:8000")
    ap.add_argument("--grid", type=int, default=64, help="cells per axis of the grid on [−3, 3]²")
    ap.add_argument("--time-steps", type=int, default=32)
    ap.add_argument("--out", default="docs/figures")
    args = ap.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    times = [0.5 * j for j in range(1, 11)]
    data = post(
        args.url, "/v1/models/propagate", {"system": DUFFING, "initial": BOX, "count": 500, "seed": 0, "times": times}
    )
    snaps = data["times"]

    # 1. the coloured scattered data
    fig, axes = plt.subplots(2, 5, figsize=(15, 6), sharex=True, sharey=True)
    vmax = max(max(s["density"]) for s in snaps)
    for ax, s, j in zip(axes.ravel(), snaps, range(1, 11), strict=True):
        p = np.array(s["points"])
        sc = ax.scatter(p[:, 0], p[:, 1], c=s["density"], s=6, cmap="jet", vmin=0, vmax=vmax)
        ax.set_title(f"$t_{{{j}}}$ = {s['time']:g}")
    fig.colorbar(sc, ax=axes, shrink=0.8, label="PDF value")
    fig.savefig(out / "duffing_data.png", dpi=110)
    plt.close(fig)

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
    axis = np.linspace(-3, 3, n + 1)
    centres = 0.5 * (axis[1:] + axis[:-1])
    for j, name in ((0, "duffing_t1_t2.png"), (7, "duffing_t8_t9.png")):
        h = model["horizons"][j]
        frames = h["frames"]
        fig, axes = plt.subplots(1, len(frames), figsize=(3.2 * len(frames), 3.4), sharey=True)
        step = max(n // 16, 1)
        top = max(float(np.max(f["density"])) for f in frames)

        def typical_speed(f):  # the 90th percentile of |v| where there is mass
            rho, v = np.array(f["density"]), np.hypot(*np.array(f["velocity"]))
            return float(np.percentile(v[rho > 0.05 * rho.max()], 90))

        speed = max(typical_speed(f) for f in frames[1:-1])
        for ax, f in zip(axes, frames, strict=True):
            rho = np.array(f["density"])
            v = np.array(f["velocity"])
            ax.pcolormesh(axis, axis, rho.T, cmap="jet", shading="flat", vmin=0, vmax=top)
            X, Y = np.meshgrid(centres[::step], centres[::step], indexing="ij")
            keep = rho[::step, ::step] > 0.05 * rho.max()  # arrows where there is mass
            ax.quiver(
                X[keep],
                Y[keep],
                v[0][::step, ::step][keep],
                v[1][::step, ::step][keep],
                color="k",
                angles="xy",
                scale_units="xy",
                scale=speed / (0.8 * step * 6 / n),
                width=0.005,
            )
            ax.set_title(f"t = {f['time']:.3f}")
            ax.set_aspect("equal")
        fig.suptitle(
            f"η{j + 1} → η{j + 2}: Benamou–Brenier reconstruction and v{j + 1} (W² = {h['squared_distance']:.4f})"
        )
        fig.savefig(out / name, dpi=100, bbox_inches="tight")
        plt.close(fig)

    # 3. simulate: the samples at t1 through the identified model to t2 … t10; the service
    # has the model (the identify job's result), so it is named, not sent back
    sim = post(
        args.url,
        "/v1/models/simulate",
        {"model_job": job_id, "points": snaps[0]["points"], "t0": times[0], "times": times[1:]},
    )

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
    w12 = np.sqrt(model["horizons"][0]["squared_distance"])
    s = (fine - fine[0]) / (fine[-1] - fine[0])
    fig, ax = plt.subplots(figsize=(5.5, 4))
    ax.plot(s, along, "o-", label="true Duffing flow (exact LP on the samples)")
    ax.plot(s, s * along[-1], "--", label="geodesic, $s\\,W(\\eta_1, \\eta_2)$ (samples)")
    ax.plot(s, s * w12, ":", label="geodesic, $s\\,W$ (Benamou–Brenier on the grid)")
    ax.set_xlabel("s = (t − t₁)/(t₂ − t₁)")
    ax.set_ylabel("W(η₁, η(t))")
    ax.legend(fontsize=8)
    fig.savefig(out / "duffing_transport_compare.png", dpi=110, bbox_inches="tight")
    plt.close(fig)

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
    print(f"figures in {out}/")
    return summary


if __name__ == "__main__":
    main()
