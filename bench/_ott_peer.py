"""OTT-JAX's entropic map at its defaults, run by another interpreter (OTT-JAX and JAX's CPU wheels in
a venv of their own: ``OTT_PYTHON=/path/to/venv/bin/python``): ``python _ott_peer.py IN.npz OUT.npz``.

IN holds ``x``, ``y`` (the samples), ``test`` (points to map) and optionally ``epsilon`` (OTT's own
units: its cost is |x − y|²) and ``tolerance``; OUT gets ``mapped``, ``seconds`` (the solve, after a
first call that compiles), ``epsilon``, ``converged`` and ``marginal_error``."""

from __future__ import annotations

import sys
import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

from ott.geometry import pointcloud  # noqa: E402
from ott.solvers import linear  # noqa: E402


def main() -> None:
    data = dict(np.load(sys.argv[1]))
    x, y, test = (jax.numpy.asarray(data[k]) for k in ("x", "y", "test"))
    kwargs = {}
    if "epsilon" in data:
        kwargs["epsilon"] = float(data["epsilon"])
    geometry = pointcloud.PointCloud(x, y, **kwargs)
    extra = {"threshold": float(data["tolerance"])} if "tolerance" in data else {}
    start = time.perf_counter()
    out = linear.solve(geometry, **extra)
    out.f.block_until_ready()
    seconds = time.perf_counter() - start
    mapped = np.asarray(out.to_dual_potentials().transport(test))
    error = float(np.abs(np.asarray(out.matrix.sum(1)) - 1 / len(x)).sum())
    np.savez(
        sys.argv[2],
        mapped=mapped,
        seconds=seconds,
        epsilon=float(geometry.epsilon),
        converged=bool(out.converged),
        marginal_error=error,
    )


if __name__ == "__main__":
    main()
