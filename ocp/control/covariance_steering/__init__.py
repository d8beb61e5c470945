r"""Multi-step covariance steering of a linear stochastic system between Gaussians.

The system :math:`x_{k+1} = A_k x_k + B_k u_k + D_k w_k`, :math:`w_k\sim\mathcal N(0, I)`,
:math:`x_0\sim\mathcal N(\mu_0,\Sigma_0)`, under the affine feedback
:math:`u_k = K_k(x_k-\mu_k) + v_k`, minimises

.. math:: J = \sum_{k=0}^{N-1} \mathbb E\,[u_k^\top R u_k + x_k^\top Q x_k]

subject to :math:`x_N\sim\mathcal N(\mu_f,\Sigma_f)` (``terminal="exact"``) or :math:`\mu_N=\mu_f`,
:math:`\Sigma_N\preceq\Sigma_f` (``"bounded"``). Without chance constraints the problem separates
(Goldshtein & Tsiotras 2017; Liu, Rapakoulias & Tsiotras 2022) into

* the **mean** part, an equality-constrained QP in :math:`(v_k, \mu_k)`:
  :math:`\min\sum v_k^\top R v_k + \mu_k^\top Q\mu_k` s.t. :math:`\mu_{k+1}=A_k\mu_k+B_kv_k`,
  :math:`\mu_N=\mu_f` — solved by OSQP (polished, so the equalities hold to rounding);
* the **covariance** part in :math:`(K_k, \Sigma_k)`:
  :math:`\min\sum\operatorname{tr}(RK_k\Sigma_kK_k^\top) + \operatorname{tr}(Q\Sigma_k)` s.t.
  :math:`\Sigma_{k+1}=(A_k+B_kK_k)\Sigma_k(A_k+B_kK_k)^\top+D_kD_k^\top`.

The covariance part is written with every :math:`\Sigma_k` PSD by construction: Cholesky
factors :math:`\Sigma_k = L_kL_k^\top` (lower triangular) and :math:`W_k = K_kL_k`, so that

.. math:: \operatorname{tr}(RK\Sigma K^\top)=\|R^{1/2}W\|_F^2, \qquad
          L_{k+1}L_{k+1}^\top = (A_kL_k+B_kW_k)(A_kL_k+B_kW_k)^\top + D_kD_k^\top,

a quadratic program with quadratic equality constraints, exactly equivalent to the original
(:math:`K_k = W_kL_k^{-1}` for :math:`\Sigma_k\succ0`), solved by IPOPT. The terminal step is
written against :math:`\Sigma_f` itself, and the bounded terminal through a PSD slack
:math:`\Sigma_f - \Sigma_N = S S^\top`. (A formulation with free symmetric :math:`\Sigma_k`
lets IPOPT wander to indefinite iterates and negative costs.) The NLP is built once per
structure — (n, m, p, N, terminal, state cost) — with all data as parameters, and cached
per process; the time limit is per call (:mod:`ocp.core.ipopt_watch`) and bounds the solves of
one call together.

Chance constraints (:mod:`.chance`) couple the two parts: the unconstrained optimum is kept
when it meets them, else it starts IPOPT on one NLP in both, and bounds its local optimum.
"""

from ocp.control.covariance_steering.chance import ChanceConstraint
from ocp.control.covariance_steering.dual import duality_gap
from ocp.control.covariance_steering.mean import MeanSolution, mean_qp, solve_mean
from ocp.control.covariance_steering.problem import (
    CERTIFICATE_TOLERANCE,
    TERMINAL_TOLERANCE,
    CovarianceSteeringProblem,
    StochasticSystem,
    Terminal,
    propagate_covariances,
    reachability_matrix,
    terminal_violation,
)
from ocp.control.covariance_steering.solve import (
    CovarianceSolution,
    CovarianceSteeringResult,
    Method,
    solve_covariance,
    steer,
)

__all__ = [
    "CERTIFICATE_TOLERANCE",
    "TERMINAL_TOLERANCE",
    "ChanceConstraint",
    "CovarianceSolution",
    "CovarianceSteeringProblem",
    "CovarianceSteeringResult",
    "MeanSolution",
    "Method",
    "StochasticSystem",
    "Terminal",
    "duality_gap",
    "mean_qp",
    "propagate_covariances",
    "reachability_matrix",
    "solve_covariance",
    "solve_mean",
    "steer",
    "terminal_violation",
]
