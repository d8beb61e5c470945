"""The ``Density`` union of the API (Gaussian, samples, grid) and the ``Grid`` it refers to."""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from models import limits
from models.arrays import (
    Covariance,
    FieldError,
    FiniteFloat,
    GridValues,
    Vector,
    _cap_length,
    _cap_samples,
    as_array,
    encodable,
    symmetric_array,
)
from ocp.core import grid as ogrid
from ocp.errors import DomainError
from ocp.transport import discrete
from ocp.transport import gaussian as og


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Gaussian(_Model):
    """A Gaussian ``N(mean, cov)``; ``cov`` symmetric PSD (tolerances in the API docs). Where the
    context fixes the kind (steering's ``initial``, feedback's ``targets``) ``kind`` may be given
    or left out, so one shape serves everywhere."""

    kind: Literal["gaussian"] | None = Field(None, description="optional here: the context fixes it")
    mean: Vector = Field(description="mean, length d")
    cov: Covariance = Field(description="covariance, d×d, symmetric positive semidefinite")

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"examples": [{"mean": [0.0, 0.0], "cov": [[1.0, 0.0], [0.0, 1.0]]}]},
    )

    @model_validator(mode="after")
    def _dims_agree(self):
        if len(self.cov) != len(self.mean):
            raise ValueError(f"cov is {len(self.cov)}×{len(self.cov)} but mean has length {len(self.mean)}")
        return self

    @property
    def dim(self) -> int:
        return len(self.mean)

    def to_ocp(self) -> og.Gaussian:
        return og.Gaussian(as_array(self.mean), symmetric_array(self.cov))

    def mass(self) -> float:
        """The mass unbalanced transport keeps: a Gaussian is a probability density."""
        return 1.0

    def on_grid(self, grid: ogrid.Grid, method: str = "auto", bandwidth: float | None = None) -> ogrid.GridDensity:
        """The PDF at the cell centres, renormalised on the box (the Gaussian truncated to it)."""
        return ogrid.gaussian_on_grid(as_array(self.mean), symmetric_array(self.cov), grid)


class GaussianDensity(Gaussian):
    kind: Literal["gaussian"]

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"examples": [{"kind": "gaussian", "mean": [0.0, 0.0], "cov": [[1.0, 0.0], [0.0, 1.0]]}]},
    )


NonNegative = Annotated[FiniteFloat, Field(ge=0)]
Point = Annotated[list[FiniteFloat], Field(min_length=1), _cap_length("max_dimension", "point dimension")]


class SamplesDensity(_Model):
    """Points, optionally with probability masses (``weights``) or PDF values (``density``).

    ``weights`` are normalised by the service. ``density`` are PDF values at the points (the
    paper's coloured scattered data): the points are then taken as draws from that density,
    equally weighted for discrete transport, and the values are used where the density must
    be put on a grid. With neither, the points are equally weighted.
    """

    kind: Literal["samples"]
    points: Annotated[list[Point], Field(min_length=1), _cap_samples("number of samples"), encodable(list[Point])] = (
        Field(description="n×d sample points")
    )
    weights: Annotated[list[NonNegative], encodable(list[NonNegative])] | None = Field(
        None, description="n probability masses ≥ 0, not all 0"
    )
    density: Annotated[list[NonNegative], encodable(list[NonNegative])] | None = Field(
        None, description="n PDF values ≥ 0 at the points"
    )

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [{"kind": "samples", "points": [[0.0, 0.0], [1.0, 0.5]], "weights": [0.25, 0.75]}]
        },
    )

    @model_validator(mode="after")
    def _consistent(self):
        width = len(self.points[0])
        for i, p in enumerate(self.points):
            if len(p) != width:
                raise ValueError(f"points: row 0 has {width} coordinates but row {i} has {len(p)}")
        for name in ("weights", "density"):
            values = getattr(self, name)
            if values is None:
                continue
            if len(values) != len(self.points):
                raise ValueError(f"{name}: {len(values)} values for {len(self.points)} points")
            try:
                total = math.fsum(values)
            except OverflowError:  # fsum raises, rather than returning inf, when a partial sum overflows
                total = math.inf
            if not total > 0:
                raise ValueError(f"{name}: all values are zero; at least one must be positive")
            if not math.isfinite(total):
                raise ValueError(f"{name}: the values sum to infinity; rescale them")
        return self

    @property
    def dim(self) -> int:
        return len(self.points[0])

    def to_ocp(self) -> discrete.Empirical:
        return discrete.Empirical.from_masses(
            as_array(self.points), None if self.weights is None else as_array(self.weights)
        )

    def mass(self) -> float:
        """The mass unbalanced transport keeps: the sum of the ``weights`` when given, else the
        number of points (a count of a population; PDF values are of the normalised density)."""
        return float(np.sum(as_array(self.weights))) if self.weights is not None else float(len(self.points))

    def on_grid(self, grid: ogrid.Grid, method: str = "auto", bandwidth: float | None = None) -> ogrid.GridDensity:
        """``interpolate`` (the default with ``density`` PDF values): linear interpolation of
        the values onto the cell centres, 0 outside the points' support (their convex hull
        less, in 2-D and 3-D, the Delaunay simplices over 3× the median size; see
        :func:`ocp.core.grid.scattered_pdf_on_grid`). ``bin`` (the
        default otherwise): each point's mass into its cell (points outside the box are
        refused). ``kernel``: a Gaussian kernel density estimate of the weighted points."""
        points = as_array(self.points)
        if method == "auto":
            method = "interpolate" if self.density is not None else "bin"
        if method == "interpolate":
            if self.density is None:
                raise DomainError("interpolation needs PDF values (density) at the points")
            return ogrid.scattered_pdf_on_grid(points, as_array(self.density), grid)
        masses = self.to_ocp().weights
        if method == "kernel":
            return ogrid.kernel_on_grid(points, masses, grid, bandwidth)
        return ogrid.samples_on_grid(points, masses, grid)


class Grid(_Model):
    """A regular grid of cells on the box ``[lower, upper]``; values live at cell centres."""

    lower: Vector
    upper: Vector
    shape: list[Annotated[int, Field(strict=True, ge=1)]] = Field(min_length=1)

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"examples": [{"lower": [-2.0, -2.0], "upper": [2.0, 2.0], "shape": [32, 32]}]},
    )

    @model_validator(mode="after")
    def _box(self):
        if not (len(self.lower) == len(self.upper) == len(self.shape)):
            raise ValueError(
                f"lower, upper and shape must have one entry per axis "
                f"(got {len(self.lower)}, {len(self.upper)}, {len(self.shape)})"
            )
        bad = [i for i, (lo, hi) in enumerate(zip(self.lower, self.upper, strict=True)) if not hi > lo]
        if bad:
            raise ValueError(f"upper must exceed lower on every axis; not on axis {bad}")
        limits.check("max_grid_cells", math.prod(self.shape), "number of grid cells")
        volume = math.prod((hi - lo) / n for lo, hi, n in zip(self.lower, self.upper, self.shape, strict=True))
        if not (math.isfinite(volume) and volume > 0):
            raise ValueError(f"the cell volume {volume:g} is not a positive finite number; rescale the box")
        return self

    @property
    def dim(self) -> int:
        return len(self.shape)

    def to_ocp(self) -> ogrid.Grid:
        return ogrid.Grid(tuple(self.lower), tuple(self.upper), tuple(self.shape))


def _non_negative(value: Any, path: str) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{path} must be a number, got {type(value).__name__}")
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"{path} must be finite and ≥ 0, got {value}")


#: what the leaves of a decoded array must be, by the leaf check of nested lists: a test, and what it says
_ARRAY_LEAVES: dict[Any, tuple[Any, str]] = {}


def _check_nested(values: Any, shape: list[int], path: str = "values", leaf=_non_negative) -> None:
    """``values`` must be nested lists following ``shape`` with leaves ``leaf`` accepts (by
    default finite numbers ≥ 0), or an array decoded from its encoded form, checked as a whole."""
    if isinstance(values, np.ndarray):
        _check_array(values, shape, path, leaf)
        return
    if len(shape) == 0:
        leaf(values, path)
        return
    if not isinstance(values, list) or len(values) != shape[0]:
        got = f"a list of {len(values)}" if isinstance(values, list) else type(values).__name__
        raise ValueError(f"{path} must be a list of {shape[0]} (following grid.shape), got {got}")
    for i, v in enumerate(values):
        _check_nested(v, shape[1:], f"{path}[{i}]", leaf)


def _check_array(values: np.ndarray, shape: list[int], path: str, leaf) -> None:
    if list(values.shape) != list(shape):
        raise ValueError(f"{path}: an encoded array of shape {list(values.shape)} where grid.shape is {list(shape)}")
    test, words = _ARRAY_LEAVES[leaf]
    bad = ~test(values)
    if bad.any():
        first = tuple(int(i) for i in np.argwhere(bad)[0])
        where = "".join(f"[{i}]" for i in first)
        raise ValueError(
            f"{path}: {int(bad.sum())} entries are not {words}, the first {path}{where} = {float(values[first])}"
        )


_ARRAY_LEAVES[_non_negative] = (lambda a: np.isfinite(a) & (a >= 0), "finite and ≥ 0")


class GridDensity(_Model):
    """Non-negative density values at the cell centres of ``grid``, nested following ``grid.shape``
    (axis 0 outermost). The service normalises the mass to 1 and reports the mass it was given."""

    kind: Literal["grid"]
    grid: Grid
    values: GridValues = Field(
        description="nested arrays following grid.shape, values ≥ 0 (or one encoded array of that shape)"
    )

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "kind": "grid",
                    "grid": {"lower": [0.0], "upper": [1.0], "shape": [4]},
                    "values": [0.5, 1.5, 1.5, 0.5],
                }
            ]
        },
    )

    @model_validator(mode="after")
    def _values_follow_grid(self):
        try:
            _check_nested(self.values, list(self.grid.shape))
        except ValueError as exc:
            raise FieldError(("values",), str(exc)) from None
        mass = float(np.sum(as_array(self.values)))
        if not mass > 0:
            raise ValueError("values: all zero; a density needs positive mass")
        if not math.isfinite(mass * self.grid.to_ocp().cell_volume):
            raise ValueError("values: the total mass overflows; rescale the values")
        return self

    @property
    def dim(self) -> int:
        return self.grid.dim

    def to_ocp(self) -> ogrid.GridDensity:
        return ogrid.GridDensity.normalised(self.grid.to_ocp(), as_array(self.values))

    def mass(self) -> float:
        """The mass it was given, Σ values × cell volume (kept by unbalanced transport)."""
        return float(np.sum(as_array(self.values)) * self.grid.to_ocp().cell_volume)

    def on_grid(self, grid: ogrid.Grid, method: str = "auto", bandwidth: float | None = None) -> ogrid.GridDensity:
        """Itself, when ``grid`` is its own grid (no resampling between grids)."""
        own = self.to_ocp()
        if own.grid != grid:
            raise DomainError(
                f"a grid density on {own.grid.shape} cells of [{list(own.grid.lower)}, {list(own.grid.upper)}] "
                f"cannot be used on a different grid ({grid.shape} cells of [{list(grid.lower)}, {list(grid.upper)}])"
            )
        return own


Density = Annotated[GaussianDensity | SamplesDensity | GridDensity, Field(discriminator="kind")]
