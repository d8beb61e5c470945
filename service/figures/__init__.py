"""Figures of job results (``GET /v1/jobs/{id}/figure``): one drawing per job kind, in the area
modules, and :func:`render`, which a worker process runs.

A drawing is ``draw(fig, request, result)``: the job's stored request and result (both as JSON
objects) onto an empty :class:`matplotlib.figure.Figure`. :func:`render` makes the figure in the
size asked for, draws, and writes PNG or SVG. Matplotlib is imported in workers only (and only
when a figure is asked for): the event loop never draws.
"""

from __future__ import annotations

import io
import json
import os
import tempfile
from collections.abc import Callable
from typing import Any

FORMATS = {"png": "image/png", "svg": "image/svg+xml"}

#: kind → the drawing of its results; "outputs" (a table of numbers) has none
KINDS = (
    "wasserstein",
    "brenier_map",
    "geodesic",
    "density_feedback",
    "covariance_steering",
    "density_steering",
    "refine",
    "propagate",
    "identify",
    "simulate",
)

DPI = 100


def _drawing(kind: str) -> Callable[[Any, dict, dict], None]:
    from service.figures import control, modelling, refinement, transport

    return {
        "wasserstein": transport.wasserstein,
        "brenier_map": transport.brenier_map,
        "geodesic": transport.geodesic,
        "density_feedback": control.density_feedback,
        "covariance_steering": control.covariance_steering,
        "density_steering": control.density_steering,
        "refine": refinement.refine,
        "propagate": modelling.propagate,
        "identify": modelling.identify,
        "simulate": modelling.simulate,
    }[kind]


def render(kind: str, request: bytes, result: bytes, fmt: str, width: int, height: int) -> bytes:
    """The figure of a ``kind`` job's result, ``width`` × ``height`` pixels, as ``fmt`` bytes
    (in a worker process)."""
    os.environ.setdefault("MPLBACKEND", "Agg")
    if "MPLCONFIGDIR" not in os.environ and not os.access(os.path.expanduser("~"), os.W_OK):
        os.environ["MPLCONFIGDIR"] = tempfile.mkdtemp(prefix="densitrack-mpl-")  # a read-only home
    import matplotlib

    matplotlib.use("Agg")
    matplotlib.rcParams["svg.fonttype"] = "none"  # text as text: searchable, selectable, small
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width / DPI, height / DPI), dpi=DPI, layout="constrained")
    _drawing(kind)(fig, json.loads(request), json.loads(result))
    out = io.BytesIO()
    # no dates nor tool versions in the file: the same result gives the same bytes
    metadata = {"Software": None} if fmt == "png" else {"Date": None, "Creator": None}
    fig.savefig(out, format=fmt, dpi=DPI, metadata=metadata)
    return out.getvalue()
