"""Linear systems ``x⁺ = A x + B u`` as the user gives them."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, model_validator

from ocp.feedback import LinearSystem as OcpLinearSystem

from .arrays import Matrix, SquareMatrix, as_array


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
