r"""Steering any density onto another through a linear system: optimal transport over it.

The least-energy transfer :math:`x_0 \to x_N` of :math:`x_{k+1} = A_k x_k + B_k u_k` (cost
:math:`\sum_k u_k^\top R u_k`) costs

.. math:: c(x_0, x_N) = (x_N - \Phi x_0)^\top G^{-1} (x_N - \Phi x_0),

with :math:`\Phi = A_{N-1}\cdots A_0` and the reachability Gramian
:math:`G = \sum_k \Phi(N,k{+}1) B_k R^{-1} B_k^\top \Phi(N,k{+}1)^\top`; its inputs are
:math:`u_k = R^{-1} B_k^\top \Phi(N,k{+}1)^\top G^{-1}(x_N - \Phi x_0)`. In continuous time
(:math:`\dot x = Ax + Bu` on :math:`[0, T]`) :math:`\Phi = e^{AT}` and
:math:`G = \int_0^T e^{A(T-\tau)} B R^{-1} B^\top e^{A^\top (T-\tau)} d\tau`, the cost
:math:`\int u^\top R u\,dt`. Steering a density at least expected energy is optimal transport
with the cost :math:`c`; after :math:`y_0 = G^{-1/2}\Phi x_0`, :math:`y_N = G^{-1/2} x_N` it is
ordinary quadratic transport (Chen, Georgiou & Pavon, "Optimal transport over a linear dynamical
system", IEEE TAC 62(5), 2017), solved here by the Bures formula (Gaussians, :mod:`.gaussian`), the exact LP
(weighted samples, :mod:`.samples`; POT's network simplex) or, for grids (:mod:`.grid`), the LP
on the cell masses or the static engine on a regular grid in reduced coordinates. With noise
(continuous time) it is the Schrödinger bridge: the entropic Bures formula, or Sinkhorn on the
cell masses.

Every path is affine in its two ends: :math:`x_k = P_k x_0 + Q_k (x_N - \Phi x_0)` and
:math:`u_k = H_k (x_N - \Phi x_0)` (:class:`~.reach.Reach`), at the steps (discrete) or at the
:math:`N + 1` equally spaced times (continuous).
"""

from ocp.control.density_steering.gaussian import steer_gaussian, steer_gaussian_bridge
from ocp.control.density_steering.grid import MAX_PAIRS, grid_feedback, steer_grid
from ocp.control.density_steering.policies import AffinePolicy, GridPolicy, SamplePolicy, SteeringResult
from ocp.control.density_steering.reach import Reach, continuous_reach, discrete_reach
from ocp.control.density_steering.samples import steer_samples

__all__ = [
    "MAX_PAIRS",
    "AffinePolicy",
    "GridPolicy",
    "Reach",
    "SamplePolicy",
    "SteeringResult",
    "continuous_reach",
    "discrete_reach",
    "grid_feedback",
    "steer_gaussian",
    "steer_gaussian_bridge",
    "steer_grid",
    "steer_samples",
]
