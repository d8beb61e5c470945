r"""Problem 1.3: refining a model's output map by the Brenier map of its prediction error.

Given the model's predicted output PDF :math:`\hat\eta` and the measured one :math:`\eta` at the
same physical time, the Brenier map :math:`\beta` with :math:`\eta=\beta_\sharp\hat\eta` corrects
the output: the refined model keeps its state equation and outputs
:math:`\hat y = \beta\circ\hat h(\hat x)` (Halder & Bhattacharya, eq. (24)). For Gaussians
:math:`\beta(y)=\mu+\Gamma(y-\hat\mu)`, so a linear output map :math:`\hat h(x) = Cx + c` refines to

.. math:: \beta\circ\hat h(x) = (\Gamma C)\,x + \mu + \Gamma(c-\hat\mu),

and the synthetic-time path between prediction and measurement is McCann's interpolant
(the paper's Theorem 2), along which :math:`W(s)=s\,W`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .distances import BrenierResult, Measure, brenier, wasserstein
from .errors import UnsupportedCombination
from .gaussian import Gaussian, GaussianMap, bures_squared


@dataclass(frozen=True)
class OutputMap:
    """``y = C x + offset``; ``C`` (p, n)."""

    C: np.ndarray
    offset: np.ndarray


@dataclass(frozen=True)
class Refinement:
    brenier: BrenierResult
    distance_before: float
    distance_after: float  # W(β♯prediction, measurement), 0 up to rounding
    refined_output_map: OutputMap | None


def refine(prediction: Measure, measurement: Measure, output_map: OutputMap | None, steps: list[float]) -> Refinement:
    result = brenier(prediction, measurement, steps)
    if isinstance(result.map, GaussianMap):
        assert isinstance(prediction, Gaussian) and isinstance(measurement, Gaussian)
        corrected = prediction.pushforward(result.map.matrix, result.map.offset)
        after = float(np.sqrt(bures_squared(corrected, measurement)))
    else:
        after = wasserstein(result.map.pushforward(), measurement).distance
    refined = None
    if output_map is not None:
        if not isinstance(result.map, GaussianMap):
            raise UnsupportedCombination(
                "a refined output map β∘h is returned only for Gaussian prediction and "
                "measurement (β affine); for samples the map is given point by point",
                loc=("output_map",),
            )
        gamma = result.map.matrix
        refined = OutputMap(gamma @ output_map.C, result.map.offset + gamma @ output_map.offset)
    return Refinement(result, result.distance, after, refined)
