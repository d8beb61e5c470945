"""Output maps as the user gives them: linear ``y = C x + offset``, written as expressions over
the state names, or composed with a correction map ``y = β(h(x))`` (what ``/v1/models/refine``
returns as ``refined_output_map``, so that it can be sent back to ``/v1/models/outputs``).

A map without ``kind`` is linear (the first version of the contract had only that one).
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

import casadi as ca
import numpy as np
from pydantic import BaseModel, BeforeValidator, ConfigDict, Discriminator, Field, Tag, model_validator

from models import limits
from models.arrays import FieldError, FiniteFloat, Matrix, Vector, as_array, decode_array
from models.densities import Grid
from models.expressions import check_names, parse
from ocp.modelling import outputs as ocp_outputs

_IDENT = r"^[A-Za-z_][A-Za-z0-9_]*$"
Name = Annotated[str, Field(pattern=_IDENT, max_length=32)]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class LinearOutputMap(_Model):
    """Linear output map ``y = C x + offset``; ``C`` p×n."""

    kind: Literal["linear"] = "linear"
    C: Matrix
    offset: Vector | None = None

    @model_validator(mode="after")
    def _shapes(self):
        if self.offset is not None and len(self.offset) != len(self.C):
            raise ValueError(f"offset has length {len(self.offset)} but C has {len(self.C)} rows")
        return self

    @property
    def input_dim(self) -> int:
        return len(self.C[0])

    @property
    def output_dim(self) -> int:
        return len(self.C)

    def to_ocp(self) -> ocp_outputs.LinearOutput:
        C = as_array(self.C)
        offset = as_array(self.offset) if self.offset is not None else np.zeros(C.shape[0])
        return ocp_outputs.LinearOutput(C, offset)


class ExpressionOutputMap(_Model):
    """``y_i = outputs[i]`` written over the state names and parameters (the safe expressions of
    systems: numbers, names, + − * / **, and the functions of :mod:`models.expressions`)."""

    kind: Literal["expression"]
    states: list[Name] = Field(min_length=1, max_length=64, description="the names of x's coordinates, in order")
    outputs: list[str] = Field(min_length=1, max_length=64, description="one expression per output y_i")
    parameters: dict[Name, FiniteFloat] = Field(default_factory=dict)

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [{"kind": "expression", "states": ["x1", "x2"], "outputs": ["x1 + 0.3*x2**2", "x2"]}]
        },
    )

    @model_validator(mode="after")
    def _parses(self):
        check_names(self.states, self.parameters)
        self._function()  # raises ExpressionError (a ValueError) naming the expression
        return self

    def _function(self) -> ca.Function:
        x = ca.SX.sym("x", len(self.states))
        symbols = {name: x[i] for i, name in enumerate(self.states)}
        symbols.update({name: ca.SX(value) for name, value in self.parameters.items()})
        y = ca.vertcat(*[parse(e, symbols, f"outputs[{i}]") for i, e in enumerate(self.outputs)])
        return ca.Function("h", [x], [y])

    @property
    def input_dim(self) -> int:
        return len(self.states)

    @property
    def output_dim(self) -> int:
        return len(self.outputs)

    def to_ocp(self) -> ocp_outputs.FunctionOutput:
        return ocp_outputs.FunctionOutput(self._function())


def _kind(value: Any) -> str:
    if isinstance(value, dict):
        return str(value.get("kind", "linear"))
    return str(getattr(value, "kind", "linear"))


OutputMap = Annotated[
    Annotated[LinearOutputMap, Tag("linear")] | Annotated[ExpressionOutputMap, Tag("expression")],
    Discriminator(_kind),
]


class GridCorrection(_Model):
    """A map known at the cell centres of ``grid`` (a ``GridMap`` as responses give it)."""

    kind: Literal["grid"]
    grid: Grid
    images: Annotated[list, BeforeValidator(decode_array)] = Field(
        description="d arrays nested following grid.shape (or encoded, as `?arrays=base64` gives them)"
    )
    potential: Annotated[Any, BeforeValidator(decode_array)] = Field(None, description="ignored here")

    @model_validator(mode="after")
    def _shape(self):
        shape = [self.grid.dim, *self.grid.shape]
        try:
            images = np.asarray(self.images, dtype=float)
        except (ValueError, TypeError):
            raise ValueError(f"images is not a numeric array of shape {shape}") from None
        if list(images.shape) != shape or not np.all(np.isfinite(images)):
            raise ValueError(f"images must be finite with shape {shape}, not {list(images.shape)}")
        return self

    @property
    def dim(self) -> int:
        return self.grid.dim

    def to_ocp(self) -> ocp_outputs.GridCorrection:
        return ocp_outputs.GridCorrection(self.grid.to_ocp(), np.asarray(self.images, dtype=float))


class AffineCorrection(_Model):
    """``β(y) = matrix y + offset`` (an ``AffineMap`` as responses give it)."""

    kind: Literal["affine"]
    matrix: Matrix
    offset: Vector

    @model_validator(mode="after")
    def _shape(self):
        d = len(self.matrix)
        if len(self.matrix[0]) != d or len(self.offset) != d:
            raise ValueError(
                f"matrix must be square and offset as long as it ({d}), got {len(self.matrix[0])}, {len(self.offset)}"
            )
        return self

    @property
    def dim(self) -> int:
        return len(self.matrix)

    def to_ocp(self) -> ocp_outputs.AffineCorrection:
        return ocp_outputs.AffineCorrection(as_array(self.matrix), as_array(self.offset))


def _check_arrays(m, loc: tuple) -> int:
    """Points m × p with a weight (not all 0) and a potential each; returns p."""
    n = len(m.points)
    limits.check("max_entropic_samples", n, "number of an entropic map's points")
    if n == 0 or not m.points[0]:
        raise FieldError((*loc, "points"), "points must be a non-empty m × p array")
    p = len(m.points[0])
    if any(len(row) != p for row in m.points):
        raise FieldError((*loc, "points"), f"points must be m × {p}: every row of {p} coordinates")
    if len(m.weights) != n or len(m.potential) != n:
        raise FieldError(
            loc, f"weights and potential need one entry per point ({n}), got {len(m.weights)}, {len(m.potential)}"
        )
    if not sum(m.weights) > 0:
        raise FieldError((*loc, "weights"), "weights are all zero")
    return p


def _arrays(m) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    w = as_array(m.weights)
    return as_array(m.points), w / w.sum(), as_array(m.potential)


class EntropicCentreArrays(_Model):
    """The centre of a debiased entropic map (an ``EntropicCentre`` as responses give it)."""

    points: Annotated[list[list[FiniteFloat]], BeforeValidator(decode_array)]
    weights: Annotated[list[Annotated[FiniteFloat, Field(ge=0)]], BeforeValidator(decode_array)]
    potential: Annotated[list[FiniteFloat], BeforeValidator(decode_array)]


class EntropicMapArrays(_Model):
    """An entropic map as responses give it (an ``EntropicMap``): T(x) = Σ_j w_j y_j e_j(x) /
    Σ_j w_j e_j(x), e_j(x) = exp((g_j − ½|x − y_j|²)/ε); with a ``centre`` C, T(x) − C(x) + x."""

    kind: Literal["entropic"]
    points: Annotated[list[list[FiniteFloat]], BeforeValidator(decode_array)] = Field(description="y_j, m × p")
    weights: Annotated[list[Annotated[FiniteFloat, Field(ge=0)]], BeforeValidator(decode_array)] = Field(
        description="w_j ≥ 0, m, not all 0 (normalised here)"
    )
    potential: Annotated[list[FiniteFloat], BeforeValidator(decode_array)] = Field(description="g_j, m")
    epsilon: Annotated[FiniteFloat, Field(gt=0)]
    centre: EntropicCentreArrays | None = Field(None, description="a debiased map's centre: the map is T − C + x")

    @model_validator(mode="after")
    def _shape(self):
        p = _check_arrays(self, ())
        if self.centre is not None and _check_arrays(self.centre, ("centre",)) != p:
            raise FieldError(("centre", "points"), f"the centre's points must have the map's {p} coordinates")
        return self

    @property
    def dim(self) -> int:
        return len(self.points[0])

    def to_entropic_map(self):
        """As an :class:`ocp.transport.entropic.EntropicMap`."""
        from ocp.transport.entropic import EntropicMap

        eps = float(self.epsilon)
        centre = None if self.centre is None else EntropicMap(*_arrays(self.centre), eps)
        return EntropicMap(*_arrays(self), eps, centre)


class EntropicCorrection(EntropicMapArrays):
    """``β`` the entropic map of two samples (an ``EntropicMap`` as responses give it): β(y) =
    Σ_j w_j y_j e_j(y) / Σ_j w_j e_j(y), e_j(y) = exp((g_j − ½|y − y_j|²)/ε); with a ``centre`` C,
    β(y) − C(y) + y."""

    def to_ocp(self) -> ocp_outputs.EntropicCorrection:
        return ocp_outputs.EntropicCorrection(self.to_entropic_map())


class ComposedOutputMap(_Model):
    """``y = β(h(x))``: ``output`` (linear or expression) followed by ``correction``."""

    kind: Literal["composed"]
    output: OutputMap
    correction: Annotated[GridCorrection | AffineCorrection | EntropicCorrection, Field(discriminator="kind")]

    @model_validator(mode="after")
    def _dims(self):
        if self.output.output_dim != self.correction.dim:
            raise FieldError(
                ("correction",),
                f"output gives {self.output.output_dim} outputs but correction acts on {self.correction.dim}",
            )
        return self

    @property
    def input_dim(self) -> int:
        return self.output.input_dim

    @property
    def output_dim(self) -> int:
        return self.correction.dim

    def to_ocp(self) -> ocp_outputs.ComposedOutput:
        return ocp_outputs.ComposedOutput(self.output.to_ocp(), self.correction.to_ocp())


AnyOutputMap = Annotated[
    Annotated[LinearOutputMap, Tag("linear")]
    | Annotated[ExpressionOutputMap, Tag("expression")]
    | Annotated[ComposedOutputMap, Tag("composed")],
    Discriminator(_kind),
]
