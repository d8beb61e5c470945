"""Problem 1.2 from sample snapshots: held-out snapshots predicted and fresh draws simulated,
against the fresh-draw floor, in 2-D and 10-D.

    python bench/identify_samples.py [--dims 2,10] [--points 2000] [--floors 3] [--grid 64]
    python bench/identify_samples.py --scale [--scale-points 10000] [--scale-dim 30]

The truth: the paper's Duffing system (α = 1, β = −1, δ = 0.5) from η₀ = U([−2, 2]²); in 10-D the
same Duffing block beside an 8-dimensional stable linear block ẏ = A y (A = −diag(0.2 … 1) plus a
skew part, η₀ uniform on [−2, 2]⁸ there too). Snapshots: independent draws of ``--points`` points
at 9 unequally spaced times (DOP853, rtol 1e-9: the bench's own integration, not the service's).
Identify (``/v1/models/identify`` without a grid, a job on 2 workers) sees every other snapshot
(t₀, t₂, …, t₈: four horizons); then, every W² an exact LP (POT) and divided by the **floor** at
its time (the mean W² between two independent draws of the true law, over ``--floors`` pairs):

* **held out**: the snapshot at t₁, t₃, t₅, t₇ against the prediction at that time — the horizon's
  source snapshot pushed to it by ``/v1/models/simulate`` (for an entropic horizon this is exactly
  its frame); beside it the exact-LP displacement interpolation of the same two snapshots (POT,
  computed here) and the independent coupling (random pairs), the baseline;
* **simulated**: fresh draws of η₀ through the model to each of t₁ … t₈, against the snapshot;
* **velocity**: the model's v(x, t) against the true field f(x) at points of the true flow (a fresh
  draw moved by it) at t₁ … t₇ and the horizons' midpoints: ‖v − f‖ / ‖f‖ (L2 over the
  points), the mean over those times, and ‖v‖/‖f‖ beside it.

In 10-D the floor is mostly the 8 linear coordinates' sampling noise (even the independent coupling
is within 1.5× of it), so the table gives the Duffing block's ratios (x₁, x₂, against their own
floor) too.

In 2-D the grid identify (``--grid`` ², the proximal default on the rasterised snapshots) on the
same data runs beside it, its predictions by simulate from the same points.

``--scale``: 10 snapshots of 10 000 points in d = 30 (sent as base64 float32) identified at the
defaults (coupling auto → entropic, ε auto; the settings' defaults but ``max_response_values``),
frames returned as base64; seconds and the workers' peak RSS.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import itertools

from _harness import PEAKS, encoded, machine, table, worker_peak_rss

TIMES = [0.0, 0.3, 0.8, 1.2, 1.9, 2.5, 3.3, 4.0, 5.0]


def linear_block(d: int) -> np.ndarray:
    rng = np.random.default_rng(123)
    m = rng.standard_normal((d, d))
    return -np.diag(np.linspace(0.2, 1.0, d)) + 0.25 * (m - m.T)


def field(x: np.ndarray, a: np.ndarray | None) -> np.ndarray:
    """The true vector field at the rows of x."""
    out = np.empty_like(x)
    out[:, 0] = x[:, 1]
    out[:, 1] = -(x[:, 0] ** 3) + x[:, 0] - 0.5 * x[:, 1]
    if a is not None:
        out[:, 2:] = x[:, 2:] @ a.T
    return out


def flow(x0: np.ndarray, t: float, a: np.ndarray | None) -> np.ndarray:
    from scipy.integrate import solve_ivp

    if t == 0:
        return x0.copy()
    shape = x0.shape
    sol = solve_ivp(
        lambda _, z: field(z.reshape(shape), a).ravel(), (0, t), x0.ravel(), method="DOP853", rtol=1e-9, atol=1e-11
    )
    return sol.y[:, -1].reshape(shape)


def draw(rng: np.random.Generator, n: int, d: int, t: float, a) -> np.ndarray:
    return flow(rng.uniform(-2, 2, (n, d)), t, a)


def w2(x: np.ndarray, y: np.ndarray, wx: np.ndarray | None = None) -> float:
    import ot

    a = np.full(len(x), 1 / len(x)) if wx is None else np.asarray(wx) / np.sum(wx)
    return float(ot.emd2(a, np.full(len(y), 1 / len(y)), ot.dist(x, y), numItermax=100_000_000))


def lp_interpolation(x: np.ndarray, y: np.ndarray, s: float):
    import ot

    n, m = len(x), len(y)
    plan = ot.emd(np.full(n, 1 / n), np.full(m, 1 / m), ot.dist(x, y), numItermax=100_000_000)
    i, k = np.nonzero(plan > 0)
    return (1 - s) * x[i] + s * y[k], plan[i, k]


def run_job(client, kind: str, request: dict, timeout: float = 3600) -> tuple[dict, float]:
    t0 = time.perf_counter()
    r = client.post("/v1/jobs", json={"kind": kind, "request": request})
    r.raise_for_status()
    job = r.json()["id"]
    while True:
        state = client.get(f"/v1/jobs/{job}").json()["state"]
        if state not in ("queued", "running"):
            break
        if time.perf_counter() - t0 > timeout:
            raise TimeoutError(job)
        time.sleep(0.05)
    result = client.get(f"/v1/jobs/{job}/result")
    if result.status_code != 200:
        raise RuntimeError(f"{kind} job {state}: {client.get(f'/v1/jobs/{job}').json()}")
    return result.json(), time.perf_counter() - t0


def samples(points: np.ndarray) -> dict:
    return {"kind": "samples", "points": points.tolist()}


def simulate(client, model: dict, points: np.ndarray, t0: float, times: list[float], queries=()) -> dict:
    body = {"model": model, "points": points.tolist(), "t0": t0, "times": times, "queries": list(queries)}
    r = client.post("/v1/models/simulate", json=body)
    if r.status_code != 200:
        raise RuntimeError(f"simulate: {r.status_code} {r.text[:500]}")
    return r.json()


def case(client, d: int, n: int, floors: int, grid: int, seed: int = 0) -> list[list]:
    a = linear_block(d - 2) if d > 2 else None
    rng = np.random.default_rng(seed)
    snaps = [draw(rng, n, d, t, a) for t in TIMES]
    pairs = [[(draw(rng, n, d, t, a), draw(rng, n, d, t, a)) for _ in range(floors)] for t in TIMES]
    floor = [np.mean([w2(p, q) for p, q in at]) for at in pairs]
    # in 10-D the floor is mostly the linear block's sampling noise: the Duffing block (x₁, x₂) alone too
    floor2 = [np.mean([w2(p[:, :2], q[:, :2]) for p, q in at]) for at in pairs]
    observed = list(range(0, len(TIMES), 2))
    held = [k for k in range(len(TIMES)) if k not in observed]
    fresh = rng.uniform(-2, 2, (n, d))
    # the velocity's reference: the true flow of a fresh draw, at the later times and the midpoints
    # (not at the last time: there a velocity needs a preimage under the last map itself, which only
    # points inside its range have)
    probe_times = sorted({*TIMES[1:-1], *[(TIMES[i] + TIMES[j]) / 2 for i, j in itertools.pairwise(observed)]})
    probe0 = rng.uniform(-2, 2, (300, d))
    probes = {t: flow(probe0, t, a) for t in probe_times}
    queries = [{"time": t, "point": p.tolist()} for t in probe_times for p in probes[t]]

    def ratio(k: int, pts: np.ndarray, weights=None) -> np.ndarray:
        """W² to the snapshot over the floor, and on the Duffing block over its floor."""
        full = w2(pts, snaps[k], weights) / floor[k]
        return np.array([full, w2(pts[:, :2], snaps[k][:, :2], weights) / floor2[k] if d > 2 else full])

    def horizon_of(k: int) -> int:
        return max(j for j, o in enumerate(observed) if o < k)

    rows = []
    # references computed here: exact-LP interpolation and the independent coupling
    lp_held, indep_held = [], []
    for k in held:
        j = horizon_of(k)
        i0, i1 = observed[j], observed[j + 1]
        s = (TIMES[k] - TIMES[i0]) / (TIMES[i1] - TIMES[i0])
        pts, mass = lp_interpolation(snaps[i0], snaps[i1], s)
        lp_held.append(ratio(k, pts, mass))
        pick = rng.permutation(n)
        indep_held.append(ratio(k, (1 - s) * snaps[i0] + s * snaps[i1][pick]))
    rows.append([f"{d}-D", "exact-LP interpolation (POT)", *summary(lp_held), "", "", "", "", block(d, lp_held)])
    rows.append([f"{d}-D", "independent coupling", *summary(indep_held), "", "", "", "", block(d, indep_held)])

    variants = [("samples, coupling entropic", {"coupling": "entropic"}), ("samples, coupling lp", {"coupling": "lp"})]
    if d == 2 and grid:
        g = {"lower": [-4.0, -4.0], "upper": [4.0, 4.0], "shape": [grid, grid]}
        # (nine frames a horizon: the grid model's field is linear in time between frames)
        variants.append((f"grid {grid}², proximal", {"grid": g, "frames_per_horizon": 9}))
    for name, options in variants:
        request = {
            "observations": [{"time": TIMES[k], "density": samples(snaps[k])} for k in observed],
            "frames_per_horizon": 2,  # (the model on samples needs none: its maps are its field)
            **options,
        }
        model, seconds = run_job(client, "identify", request)
        predicted = []
        for k in held:
            j = horizon_of(k)
            out = simulate(client, model, snaps[observed[j]], TIMES[observed[j]], [TIMES[k]])
            predicted.append(ratio(k, np.asarray(out["times"][0]["points"])))
        later = list(range(1, len(TIMES)))
        out = simulate(client, model, fresh, TIMES[0], [TIMES[k] for k in later], queries)
        simulated = [ratio(k, np.asarray(p["points"])) for k, p in zip(later, out["times"], strict=True)]
        v = np.asarray(out["velocities"]).reshape(len(probe_times), len(probe0), d)
        errors = [
            np.linalg.norm(v[i] - field(probes[t], a)) / np.linalg.norm(field(probes[t], a))
            for i, t in enumerate(probe_times)
        ]
        speeds = [np.linalg.norm(v[i]) / np.linalg.norm(field(probes[t], a)) for i, t in enumerate(probe_times)]
        eps = [h.get("epsilon_choice", {}).get("epsilon") for h in model["horizons"]]
        note = f"{seconds:.1f} s" + (f", ε/median {np.mean(eps_ratio(model)):.3g}" if all(eps) else "")
        rows.append(
            [
                f"{d}-D",
                name,
                *summary(predicted),
                *summary(simulated),
                f"{np.mean(errors):.3f} ({np.mean(speeds):.2f})",
                note,
                block(d, predicted, simulated),
            ]
        )
    print(f"floors ({d}-D):", " ".join(f"{f:.4g}" for f in floor), flush=True)
    return rows


def eps_ratio(model: dict) -> list[float]:
    return [h["epsilon_choice"]["epsilon"] / h["epsilon_choice"]["scale"] for h in model["horizons"]]


def summary(values: list[np.ndarray]) -> list[str]:
    full = [v[0] for v in values]
    return [f"{np.mean(full):.2f}", f"{np.min(full):.2f}–{np.max(full):.2f}"]


def block(d: int, held: list[np.ndarray], simulated: list[np.ndarray] | None = None) -> str:
    """The Duffing block's held-out and simulated ratios (mean, and the largest simulated)."""
    if d == 2:
        return ""
    text = f"{np.mean([v[1] for v in held]):.2f}"
    if simulated:
        text += f" / {np.mean([v[1] for v in simulated]):.2f} (≤ {np.max([v[1] for v in simulated]):.2f})"
    return text


def scale(client, n: int, d: int, snapshots: int = 10) -> None:
    rng = np.random.default_rng(7)
    rotation = np.linalg.qr(rng.standard_normal((d, d)))[0]
    x = rng.standard_normal((n, d)) * np.linspace(0.5, 2.0, d)
    obs = []
    for j in range(snapshots):
        obs.append({"time": 0.5 * j + 0.1 * j * j, "density": {"kind": "samples", "points": encoded(x)}})
        x = 0.95 * x @ rotation.T + 0.2 + 0.1 * rng.standard_normal((n, d))
    request = {"observations": obs, "frames_per_horizon": 2}
    t0 = time.perf_counter()
    r = client.post("/v1/jobs?arrays=base64", json={"kind": "identify", "request": request})
    r.raise_for_status()
    job = r.json()["id"]
    peak = 0
    while client.get(f"/v1/jobs/{job}").json()["state"] in ("queued", "running"):
        peak = max(peak, worker_peak_rss())
        time.sleep(0.2)
    seconds = time.perf_counter() - t0
    result = client.get(f"/v1/jobs/{job}/result?arrays=base64")
    peak = max(peak, worker_peak_rss())
    status = client.get(f"/v1/jobs/{job}").json()
    horizons = result.json()["horizons"] if result.status_code == 200 else []
    print(
        table(
            [
                "snapshots × points × d",
                "state",
                "seconds (submit → done)",
                "workers' peak RSS",
                "horizons",
                "iterations",
            ],
            [
                [
                    f"{snapshots} × {n} × {d}",
                    status["state"],
                    f"{seconds:.1f}",
                    f"{peak / 2**30:.2f} GB",
                    len(horizons),
                    " ".join(str(h["sinkhorn"]["iterations"]) for h in horizons),
                ]
            ],
        )
    )
    print(f"response: {len(result.content) / 2**20:.0f} MB (base64 arrays)")
    print("peak RSS by process (MB):", {pid: round(v / 2**20) for pid, v in sorted(PEAKS.items())})


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--dims", default="2,10")
    p.add_argument("--points", type=int, default=2000)
    p.add_argument("--floors", type=int, default=3)
    p.add_argument("--grid", type=int, default=64)
    p.add_argument("--scale", action="store_true")
    p.add_argument("--scale-points", type=int, default=10_000)
    p.add_argument("--scale-dim", type=int, default=30)
    args = p.parse_args()

    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.settings import Settings

    # the defaults but one: 9 horizons × (2 frames + the map) of 10 000 points in 30-D are 8.46 M
    # numbers, past the default max_response_values (8 388 608)
    settings = Settings(workers=2, max_response_values=2**24)
    print(machine())
    with TestClient(create_app(settings)) as client:
        if args.scale:
            scale(client, args.scale_points, args.scale_dim)
            return
        rows = []
        for d in (int(v) for v in args.dims.split(",")):
            rows += case(client, d, args.points, args.floors, args.grid)
        print(
            table(
                [
                    "d",
                    "model",
                    "held out / floor (mean)",
                    "range",
                    "simulated / floor (mean)",
                    "range",
                    "velocity rel. L2 (‖v‖/‖f‖)",
                    "identify",
                    "x₁, x₂ only: held out / simulated",
                ],
                rows,
            )
        )


if __name__ == "__main__":
    main()
