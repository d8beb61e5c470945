r"""Exact optimal transport between discrete (weighted point) measures.

For :math:`\alpha=\sum_i a_i\delta_{x_i}` and :math:`\beta=\sum_j b_j\delta_{y_j}` the squared
2-Wasserstein distance is the value of the linear program

.. math:: W_2^2 = \min_{P\ge0,\;P\mathbf 1=a,\;P^\top\mathbf 1=b}\;\sum_{ij}P_{ij}\|x_i-y_j\|^2,

solved exactly by POT's network simplex (``ot.emd``, Bonneel et al. 2011). In one dimension
the optimal plan is monotone and :math:`W_2^2=\int_0^1|F^{-1}(t)-G^{-1}(t)|^2dt` is evaluated
exactly from the sorted samples (``ot.wasserstein_1d``), in :math:`O(n\log n)`.

The barycentric projection :math:`T(x_i) = \sum_j P_{ij}y_j / a_i` of an optimal plan is the
discrete stand-in for the Brenier map; it is exact (a permutation) when the plan is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ocp.errors import DomainError, SolverFailure

#: Network-simplex iteration cap; ample for the service's sample limits (the default of
#: POT, 1e5, is too small beyond a few hundred points and returns a non-optimal plan).
EMD_MAX_ITERATIONS = 100_000_000


@dataclass(frozen=True)
class Empirical:
    """Weighted points: ``points`` (n, d), ``weights`` (n,) positive and summing to 1."""

    points: np.ndarray
    weights: np.ndarray

    @property
    def dim(self) -> int:
        return int(self.points.shape[1])

    @classmethod
    def from_masses(cls, points: np.ndarray, masses: np.ndarray | None = None) -> Empirical:
        """Normalise non-negative masses (equal ones when ``None``) and drop zero-mass points."""
        points = np.asarray(points, dtype=float)
        if masses is None:
            masses = np.ones(points.shape[0])
        masses = np.asarray(masses, dtype=float)
        keep = masses > 0
        masses = masses[keep]
        return cls(points[keep], masses / masses.sum())


@dataclass(frozen=True)
class DiscretePlan:
    """The exact LP's optimal plan between weighted samples, its value W₂², and the LP's dual
    potentials (f, g) for the cost |x − y|²: f_i + g_j ≤ |x_i − y_j|², with equality on the plan."""

    squared_distance: float
    plan: np.ndarray  # (n, m), rows sum to the source weights
    potentials: tuple[np.ndarray, np.ndarray] | None = None


def _emd(source: Empirical, target: Empirical, want_plan: bool):
    import ot  # 1.5 s of imports (scipy.stats among them): not at the service's start

    cost = ot.dist(source.points, target.points)  # squared Euclidean
    if not np.all(np.isfinite(cost)):
        raise DomainError("squared distances between the points overflow; rescale the coordinates")
    plan, log = ot.emd(source.weights, target.weights, cost, numItermax=EMD_MAX_ITERATIONS, log=True)
    if log.get("warning"):
        raise SolverFailure(f"the exact transport LP stopped early: {log['warning']}")
    return float(log["cost"]), (plan if want_plan else None), (np.asarray(log["u"]), np.asarray(log["v"]))


def exact_squared_distance(source: Empirical, target: Empirical) -> float:
    """W₂² between weighted points by the exact LP (see the module's formula).

    Parameters
    ----------
    source, target : Empirical
        (n, d) and (m, d) points with weights summing to 1.
    """
    return _emd(source, target, want_plan=False)[0]


def exact_plan(source: Empirical, target: Empirical) -> DiscretePlan:
    """The optimal plan of the exact LP and its value.

    Returns
    -------
    DiscretePlan
        ``plan`` (n, m), rows summing to the source weights, columns to the target's, and the
        LP's dual potentials.
    """
    value, plan, potentials = _emd(source, target, want_plan=True)
    return DiscretePlan(value, plan, potentials)


def quantile_squared_distance(source: Empirical, target: Empirical) -> float:
    """Exact W₂² of two weighted 1-D measures from their quantile functions."""
    import ot

    return float(ot.wasserstein_1d(source.points[:, 0], target.points[:, 0], source.weights, target.weights, p=2))


def barycentric_images(source: Empirical, target: Empirical, plan: np.ndarray) -> np.ndarray:
    """``T(x_i) = Σ_j P_ij y_j / a_i`` for every source point (n, d)."""
    return (plan @ target.points) / source.weights[:, None]


def entropic_plan(
    a: np.ndarray,
    b: np.ndarray,
    cost: np.ndarray,
    reg: float,
    tolerance: float = 1e-9,
    max_iterations: int = 20_000,
    deadline: float | None = None,
) -> np.ndarray:
    r"""The plan :math:`P = \mathrm{diag}(a)\,e^{(f ⊕ g - C)/\mathrm{reg}}\,\mathrm{diag}(b)` of
    :math:`\min_P ⟨C, P⟩ + \mathrm{reg}\,KL(P \,|\, a ⊗ b)` with marginals ``a`` and ``b``.

    Sinkhorn's scalings in the kernel domain with the potentials absorbed into the kernel whenever
    the scalings grow (log-stabilised), and ε-scaling: the regularisation halves from the cost's
    range down to ``reg``, each stage warm-starting the next (Schmitzer, "Stabilized sparse
    scaling algorithms for entropy regularized transport problems", SIAM J. Sci. Comput. 41(3),
    2019). Stops when the rows' marginal error (ℓ¹) is below ``tolerance``; raises
    :class:`SolverFailure` when ``max_iterations`` or ``deadline`` (``time.perf_counter()``) come
    first. POT's ε-scaling stopped with marginal errors near 1 on a 1024 × 1024 case where this
    converges."""
    import time

    a, b = np.asarray(a, float), np.asarray(b, float)
    f, g = np.zeros(len(a)), np.zeros(len(b))
    r = max(float(cost.max() - cost.min()), reg)
    done, err = 0, np.inf
    while True:
        last = r <= reg
        K = np.exp((f[:, None] + g[None, :] - cost) / r)
        u, v = np.ones(len(a)), np.ones(len(b))
        for it in range(max_iterations - done):
            Kv = K @ (b * v)
            u = 1.0 / Kv
            v = 1.0 / (K.T @ (a * u))
            if it % 10 == 9:
                err = float(np.abs(a * u * (K @ (b * v)) - a).sum())
                if err < (tolerance if last else 1e-3) or not np.isfinite(err):
                    break
                if deadline is not None and time.perf_counter() > deadline:
                    raise SolverFailure(f"Sinkhorn ran out of time (marginal error {err:.2g} at reg {r:.3g})")
            if max(np.abs(np.log(u)).max(), np.abs(np.log(v)).max()) > 30:  # absorb
                f, g = f + r * np.log(u), g + r * np.log(v)
                K = np.exp((f[:, None] + g[None, :] - cost) / r)
                u, v = np.ones(len(a)), np.ones(len(b))
        done += it + 1
        f, g = f + r * np.log(u), g + r * np.log(v)
        if not np.isfinite(err) or done >= max_iterations:
            raise SolverFailure(f"Sinkhorn did not converge (marginal error {err:.2g} after {done} iterations)")
        if last:
            return a[:, None] * np.exp((f[:, None] + g[None, :] - cost) / r) * b[None, :]
        r = max(r / 2.0, reg)
