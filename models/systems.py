"""Systems as the user gives them: discrete-time linear ``x⁺ = A x + B u`` (Problem 1.1) and
continuous-time ``ẋ = f(x, t)`` — linear or written as expressions — for propagation."""

from __future__ import annotations

from typing import Annotated, Literal

import casadi as ca
from pydantic import BaseModel, ConfigDict, Field, model_validator

from models.arrays import FiniteFloat, Matrix, SquareMatrix, as_array
from models.expressions import check_names, parse
from ocp.control.feedback import LinearSystem as OcpLinearSystem
from ocp.modelling.liouville import ContinuousSystem


class LinearSystem(BaseModel):
    """Discrete-time linear system ``x_{j+1} = A x_j + B u_j``; ``A`` d×d, ``B`` d×m."""

    A: SquareMatrix = Field(description="state matrix, d×d")
    B: Matrix = Field(description="input matrix, d×m")

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"examples": [{"A": [[1.0, 0.1], [0.0, 1.0]], "B": [[0.0], [0.1]]}]},
    )

    @model_validator(mode="after")
    def _shapes(self):
        if len(self.B) != len(self.A):
            raise ValueError(f"B has {len(self.B)} rows but A is {len(self.A)}×{len(self.A)}")
        return self

    @property
    def dim(self) -> int:
        return len(self.A)

    def to_ocp(self) -> OcpLinearSystem:
        return OcpLinearSystem(as_array(self.A), as_array(self.B))


_IDENT = r"^[A-Za-z_][A-Za-z0-9_]*$"


class OdeSystem(BaseModel):
    """A nonlinear system ẋ = f(x, t), y = h(x, t) written as expressions (see
    :mod:`models.expressions`: numbers, states, parameters, ``t``, + − * / **, and sin, cos,
    tan, exp, log, sqrt, tanh, sinh, cosh, atan, abs, sign, pi)."""

    kind: Literal["ode"]
    states: list[Annotated[str, Field(pattern=_IDENT, max_length=32)]] = Field(min_length=1, max_length=64)
    parameters: dict[Annotated[str, Field(pattern=_IDENT, max_length=32)], FiniteFloat] = Field(default_factory=dict)
    rhs: list[str] = Field(description="f_i(x, t), one expression per state")
    output: list[str] | None = Field(None, description="h(x, t); default y = x")

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "kind": "ode",
                    "states": ["x1", "x2"],
                    "parameters": {"alpha": 1.0, "beta": -1.0, "delta": 0.5},
                    "rhs": ["x2", "-alpha*x1**3 - beta*x1 - delta*x2"],
                }
            ]
        },
    )

    @model_validator(mode="after")
    def _parses(self):
        check_names(self.states, self.parameters)
        if len(self.rhs) != len(self.states):
            raise ValueError(f"rhs: {len(self.rhs)} expressions for {len(self.states)} states")
        self.to_ocp()  # raises ExpressionError (a ValueError) naming the expression
        return self

    @property
    def dim(self) -> int:
        return len(self.states)

    def to_ocp(self) -> ContinuousSystem:
        x = ca.SX.sym("x", len(self.states))
        t = ca.SX.sym("t")
        symbols = {name: x[i] for i, name in enumerate(self.states)}
        symbols.update({name: ca.SX(value) for name, value in self.parameters.items()})
        symbols["t"] = t
        f = ca.vertcat(*[parse(e, symbols, f"rhs[{i}]") for i, e in enumerate(self.rhs)])
        h = (
            x
            if self.output is None
            else ca.vertcat(*[parse(e, symbols, f"output[{i}]") for i, e in enumerate(self.output)])
        )
        return ContinuousSystem(x, t, f, h)


class LinearOde(BaseModel):
    """ẋ = A x, y = C x (C = I by default)."""

    kind: Literal["linear"]
    A: SquareMatrix
    C: Matrix | None = None

    model_config = ConfigDict(extra="forbid")

    @model_validator(mode="after")
    def _shapes(self):
        if self.C is not None and len(self.C[0]) != len(self.A):
            raise ValueError(f"C has {len(self.C[0])} columns but A is {len(self.A)}×{len(self.A)}")
        return self

    @property
    def dim(self) -> int:
        return len(self.A)

    def to_ocp(self) -> ContinuousSystem:
        x = ca.SX.sym("x", self.dim)
        A = ca.DM(as_array(self.A))
        h = x if self.C is None else ca.mtimes(ca.DM(as_array(self.C)), x)
        return ContinuousSystem(x, ca.SX.sym("t"), ca.mtimes(A, x), h)


ContinuousSystemModel = Annotated[OdeSystem | LinearOde, Field(discriminator="kind")]
