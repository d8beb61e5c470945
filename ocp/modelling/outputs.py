"""Output maps y = h(x), evaluated at many states at once: linear, given by a CasADi function of
the state (the service's safe expressions), or composed with a correction map y = β(h(x)) (the
refined output map of Problem 1.3)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from ocp.core.grid import Grid


class OutputMap(Protocol):
    """What an output map is to the refinement: its input and output dimensions and its value at
    states (n, input_dim) → (n, output_dim)."""

    input_dim: int
    output_dim: int

    def __call__(self, states: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class LinearOutput:
    """``y = C x + offset``; ``C`` (p, n)."""

    C: np.ndarray
    offset: np.ndarray

    @property
    def input_dim(self) -> int:
        return int(self.C.shape[1])

    @property
    def output_dim(self) -> int:
        return int(self.C.shape[0])

    def __call__(self, states: np.ndarray) -> np.ndarray:
        return np.asarray(states, float) @ self.C.T + self.offset


@dataclass(frozen=True)
class FunctionOutput:
    """``y = h(x)`` with ``h`` a CasADi function of one column input (n) and one output (p)."""

    function: Any  # casadi.Function of one column input (n) and one output (p)

    @property
    def input_dim(self) -> int:
        return int(self.function.size1_in(0))

    @property
    def output_dim(self) -> int:
        return int(self.function.size1_out(0))

    def __call__(self, states: np.ndarray) -> np.ndarray:
        states = np.asarray(states, float).reshape(-1, self.input_dim)
        if len(states) == 0:
            return np.zeros((0, self.output_dim))
        values = np.asarray(self.function.map(len(states))(states.T)).reshape(self.output_dim, -1).T
        return values


@dataclass(frozen=True)
class AffineCorrection:
    """``β(y) = matrix y + offset`` (the Gaussian Brenier map)."""

    matrix: np.ndarray
    offset: np.ndarray

    @property
    def dim(self) -> int:
        return int(self.matrix.shape[0])

    def evaluate(self, points: np.ndarray) -> np.ndarray:
        return np.asarray(points, float) @ self.matrix.T + self.offset


@dataclass(frozen=True)
class GridCorrection:
    """``β`` known at the cell centres of ``grid`` (``images`` (d, *shape)), evaluated as
    :meth:`ocp.maps.GridMap.evaluate` does."""

    grid: Grid
    images: np.ndarray

    @property
    def dim(self) -> int:
        return self.grid.dim

    def evaluate(self, points: np.ndarray) -> np.ndarray:
        from ocp.core.grid_map import evaluate_on_grid

        return evaluate_on_grid(self.grid, self.images, points)


@dataclass(frozen=True)
class EntropicCorrection:
    """``β`` the entropic map of weighted samples (:class:`ocp.transport.entropic.EntropicMap`)."""

    map: Any  # ocp.transport.entropic.EntropicMap

    @property
    def dim(self) -> int:
        return int(self.map.dim)

    def evaluate(self, points: np.ndarray) -> np.ndarray:
        return self.map.evaluate(points)


@dataclass(frozen=True)
class ComposedOutput:
    """``y = β(h(x))``: the output map ``output`` followed by the correction ``correction``."""

    output: LinearOutput | FunctionOutput
    correction: AffineCorrection | GridCorrection | EntropicCorrection

    @property
    def input_dim(self) -> int:
        return self.output.input_dim

    @property
    def output_dim(self) -> int:
        return self.correction.dim

    def __call__(self, states: np.ndarray) -> np.ndarray:
        return self.correction.evaluate(self.output(states))
