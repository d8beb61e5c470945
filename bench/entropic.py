"""Entropic maps from samples (``method: entropic``): how well the default ε recovers a known Brenier
map, refinement against the fresh-draw floor, and a 10 000 × 10 000 solve in d = 30 — each beside its
peers in the same run.

    python bench/entropic.py [--quick] [--skip-scale]

* **Accuracy** (d = 2, 8, 32; n = 2000 on each side, the target an independent draw of T♯source for a
  known T = ∇φ, ``tests.cases.KnownBrenierMap``): L2-UVP (Korotin et al. 2021, %) of the identity,
  of ``epsilon: "auto"``, of the best ε of the same ladder in hindsight, of POT's
  ``ot.da.SinkhornTransport()`` at its defaults and of OTT-JAX's entropic map at its defaults
  (``to_dual_potentials().transport``; run by ``OTT_PYTHON``, a venv with ott-jax and jax[cpu], when
  set).
* **Refinement** (p = 2 with one mode and two, p = 6 with two; n = 2000): fresh model states pushed through β ∘ h against a fresh draw
  of the measurement, W₂² over the floor (two fresh draws of the measurement), over 5 fits × 3
  draws, for the plain and the debiased map (``epsilon: "auto"`` both); beside them, a bootstrap resample of the measured sample β was fitted to, against the same
  fresh draws (the floor of what the data allow).
* **Scale** (n = m = 10 000, d = 30, ε = 0.05 × the median of ½|x − y|²): seconds, peak RSS of the
  process, ℓ¹ marginal error and 10 000 new points evaluated; POT's ``ot.sinkhorn(method=
  "sinkhorn_log")`` on the same problem (its dense cost matrix), and OTT-JAX's, each in a process of
  its own.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")  # as in the service's workers
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
from _harness import ROOT, machine, table

from ocp.transport.discrete import Empirical
from ocp.transport.entropic import choose_epsilon, median_cost, sinkhorn
from tests.cases import KnownBrenierMap


def _ott(x, y, test, **extra) -> dict | None:
    python = os.environ.get("OTT_PYTHON")
    if not python:
        return None
    with tempfile.TemporaryDirectory() as tmp:
        np.savez(f"{tmp}/in.npz", x=x, y=y, test=test, **extra)
        started = time.perf_counter()
        done = subprocess.run(
            [python, str(ROOT / "bench" / "_ott_peer.py"), f"{tmp}/in.npz", f"{tmp}/out.npz"],
            check=False,
            capture_output=True,
            text=True,
        )
        if done.returncode != 0:
            print("OTT-JAX failed:", done.stderr[-500:], file=sys.stderr)
            return None
        out = dict(np.load(f"{tmp}/out.npz").items())
        out["wall"] = time.perf_counter() - started
        return out


def accuracy(n: int, dims: list[int]) -> None:
    import ot

    rows = []
    for d in dims:
        T = KnownBrenierMap(d)
        x, y, test = T.source(n, 1), T(T.source(n, 2)), T.source(4000, 99)
        source, target = Empirical.from_masses(x), Empirical.from_masses(y)
        started = time.perf_counter()
        choice = choose_epsilon(source, target)
        chosen = sinkhorn(source, target, choice.epsilon)
        auto_seconds = time.perf_counter() - started
        auto = T.uvp(chosen.map.evaluate(test), test)
        ladder = [T.uvp(sinkhorn(source, target, e).map.evaluate(test), test) for e in choice.ladder]
        best = int(np.argmin(ladder))
        pot = ot.da.SinkhornTransport()
        pot.fit(Xs=x, Xt=y)
        pot_uvp = T.uvp(pot.transform(Xs=test), test)
        ott = _ott(x, y, test)
        rows.append(
            [
                d,
                T.uvp(test, test),
                auto,
                f"{choice.epsilon / choice.scale:.4g}",
                auto_seconds,
                ladder[best],
                f"{choice.ladder[best] / choice.scale:.4g}",
                auto / ladder[best],
                pot_uvp,
                "—" if ott is None else float(T.uvp(ott["mapped"], test)),
            ]
        )
    print(f"\nAccuracy: L2-UVP % (lower is better), n = {n}, {machine()}")
    print(
        table(
            [
                "d",
                "identity",
                "auto",
                "auto ε/median",
                "auto s",
                "best in hindsight",
                "its ε/median",
                "auto/best",
                "POT default",
                "OTT-JAX default",
            ],
            rows,
        )
    )


def refinement(n: int, repeats: int = 5, draws: int = 3) -> None:
    """β from ``repeats`` independent training pairs; each scored on ``draws`` fresh draws. Beside the
    floor (two fresh draws of the measurement) the floor of the data: a bootstrap resample of the
    measured sample β was fitted to (a model that reproduces the measurement data exactly)."""
    import ot

    from ocp.modelling.outputs import ComposedOutput, EntropicCorrection, LinearOutput
    from ocp.transport.entropic import entropic_map

    def w2(a, b):
        return float(ot.emd2([], [], ot.dist(a, b), numItermax=10**8))

    rows = []
    for p, modes in ((2, 1), (2, 2), (6, 2)):
        r = np.random.default_rng(p)
        q, _ = np.linalg.qr(r.normal(size=(p, p)))

        def states(k, r=r, p=p, modes=modes):
            side = np.where(r.integers(0, modes, k)[:, None] == 0, 1.0, -1.0) if modes == 2 else 0.0
            return r.normal(size=(k, p)) * 0.7 + side * np.ones(p) / np.sqrt(p) * 1.5

        def truth(x, q=q):
            z = x @ q.T
            return 1.4 * z + 0.4 * np.tanh(2 * z) + 0.8

        h = LinearOutput(np.eye(p), np.zeros(p))
        floor, before, after, debiased, boot = [], [], [], [], []
        for _ in range(repeats):
            measured, predicted = truth(states(n)), Empirical.from_masses(h(states(n)))
            refined = [
                ComposedOutput(
                    h, EntropicCorrection(entropic_map(predicted, Empirical.from_masses(measured), None, debias=d).map)
                )
                for d in (False, True)
            ]
            for _ in range(draws):
                fresh, x = truth(states(n)), states(n)
                floor.append(w2(truth(states(n)), fresh))
                before.append(w2(h(x), fresh))
                after.append(w2(refined[0](x), fresh))
                debiased.append(w2(refined[1](x), fresh))
                boot.append(w2(measured[r.integers(0, n, n)], fresh))
        f = np.mean(floor)
        rows.append([p, modes, f, *(np.mean(v) / f for v in (before, after, debiased, boot))])
    print(
        f"\nRefinement: W₂² to a fresh draw of the measurement over the floor, n = {n}, {repeats} fits × {draws} draws"
    )
    headers = ["p", "modes", "floor W₂²", "unrefined", "refined", "refined, debias", "bootstrap of the measured sample"]
    print(table(headers, rows))


SCALE_SCRIPT = """
import json, resource, sys, time
import numpy as np
n, d, which = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
r = np.random.default_rng(0)
x = r.normal(size=(n, d)); y = 0.8 * r.normal(size=(n, d)) + 0.5 + 0.3 * np.tanh(r.normal(size=(n, d)))
new = r.normal(size=(n, d))
from ocp.transport.entropic import median_cost
eps = 0.05 * median_cost(x, y)
out = {"epsilon": eps}
if which == "ours":
    from ocp.transport.discrete import Empirical
    from ocp.transport.entropic import sinkhorn
    t = time.perf_counter(); s = sinkhorn(Empirical.from_masses(x), Empirical.from_masses(y), eps)
    out.update(seconds=time.perf_counter() - t, error=s.marginal_error, iterations=s.report.iterations)
    t = time.perf_counter(); s.map.evaluate(new); out["evaluate"] = time.perf_counter() - t
else:
    import ot
    a = np.full(n, 1 / n)
    t = time.perf_counter()
    M = ot.dist(x, y) / 2
    P, log = ot.sinkhorn(a, a, M, eps, method="sinkhorn_log", stopThr=1e-4, numItermax=10000, log=True)
    out.update(seconds=time.perf_counter() - t, error=float(np.abs(P.sum(1) - a).sum()), iterations=int(log["niter"]))
out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps(out))
"""


def scale(n: int, d: int) -> None:
    rows = []
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    for which in ("ours", "pot"):
        done = subprocess.run(
            [sys.executable, "-c", SCALE_SCRIPT, str(n), str(d), which],
            check=False,
            capture_output=True,
            text=True,
            env=env,
        )
        if done.returncode != 0:
            rows.append([which, "failed: " + done.stderr.strip().splitlines()[-1][:80], "", "", "", ""])
            continue
        o = json.loads(done.stdout)
        rows.append(
            [
                "densitrack (blocked, ε-scaling)" if which == "ours" else "POT sinkhorn_log (dense)",
                o["seconds"],
                o["peak_rss_mb"],
                o["error"],
                o["iterations"],
                o.get("evaluate", "—"),
            ]
        )
    r = np.random.default_rng(0)
    x = r.normal(size=(n, d))
    y = 0.8 * r.normal(size=(n, d)) + 0.5 + 0.3 * np.tanh(r.normal(size=(n, d)))
    ott = _ott(x, y, r.normal(size=(n, d)), epsilon=2 * 0.05 * median_cost(x, y), tolerance=1e-4)
    if ott is not None:
        rows.append(["OTT-JAX (dense, float64)", float(ott["seconds"]), "—", float(ott["marginal_error"]), "—", "—"])
    print(f"\nScale: n = m = {n}, d = {d}, ε = 0.05 × median ½|x − y|², marginal ℓ¹ ≤ 1e-4, {machine()}")
    print(table(["solver", "seconds", "peak RSS MB", "marginal ℓ¹", "iterations", "evaluate n new s"], rows))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true", help="n = 500, d = 2 and 8, scale at 2000")
    parser.add_argument("--skip-scale", action="store_true")
    parser.add_argument("--only", choices=["accuracy", "refinement", "scale"], help="one part alone")
    args = parser.parse_args()
    n = 500 if args.quick else 2000
    if args.only in (None, "accuracy"):
        accuracy(n, [2, 8] if args.quick else [2, 8, 32])
    if args.only in (None, "refinement"):
        refinement(n)
    if args.only in (None, "scale") and not args.skip_scale:
        scale(2000 if args.quick else 10_000, 30)


if __name__ == "__main__":
    main()
