"""The Benamou–Brenier problem on a regular grid, independent of any solver.

Given two densities ρ₀, ρ₁ of equal mass on the box of a :class:`~ocp.core.grid.Grid`, find
the curve s ↦ ρ(·, s), s ∈ [0, 1], and the velocity v(x, s) solving

    W₂²(ρ₀, ρ₁) = min ∫₀¹ ∫ |v|² ρ dx ds   subject to  ∂ₛρ + ∇·(ρ v) = 0,
                                             ρ(·, 0) = ρ₀, ρ(·, 1) = ρ₁,

with no flux through the boundary of the box (Benamou & Brenier, Numer. Math. 2000).
In the momentum m = ρ v the problem is convex: min ∫∫ |m|²/ρ subject to the linear
continuity equation.

Three extensions, each optional, which a static map cannot express:

* an **obstacle** O (a boolean mask of cells): ρ = 0 and m = 0 on O at every s, so mass goes
  around it (Papadakis, Peyré & Oudet treat it as an infinite cost in the same splitting);
* a **running potential** V(x): the cost ∫₀¹∫ V ρ dx ds is added (reported apart, as
  ``potential_energy``; a constant V adds V × mass and changes nothing else);
* **unbalanced** mass, Wasserstein–Fisher–Rao with length scale δ (Chizat, Peyré, Schmitzer &
  Vialard 2018; Kondratyev, Monsaingeon & Vorotnikov 2016): a source ζ in
  ∂ₛρ + ∇·m = ζ, and the action ∫₀¹∫ (|m|² + δ² ζ²)/ρ dx ds — with the growth rate α = ζ/ρ,
  ∫∫ (|v|² + δ² α²) ρ. The densities keep their masses. Between a·g and b·g the geodesic is
  pure growth, ρ_s = ((1 − s)√a + s√b)² g, and WFR² = 4δ² (√b − √a)² ∫ g; as δ → ∞ with
  equal masses it is W₂².

Solvers (:mod:`.proximal`, :mod:`.ipopt`) take a :class:`BenamouBrenierProblem` and
return a :class:`GeodesicResult`; both use the staggered discretisation of
:mod:`.staggered`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ocp.core.grid import Grid, check_box, unit_density
from ocp.core.report import SolverReport
from ocp.errors import DomainError

DENSITY_FLOOR = 1e-4
"""Relative density floor: where ρ(·, s) < DENSITY_FLOOR · max ρ(·, s) the velocity is
reported as 0 (the momentum there is 0 up to the solver's tolerance, and m/ρ would be
noise)."""


OBSTACLE_SPILL = 1e-6
"""The share of a density's mass that may lie under the obstacle (a rasterised Gaussian's
tail, say): it is removed (and a balanced density renormalised); more is refused."""


@dataclass(frozen=True)
class BenamouBrenierProblem:
    """Source and target as PDF values at the cell centres of ``grid`` (normalised to unit
    mass here, unless ``length_scale`` is given), and ``time_steps`` T, the number of cells of
    the synthetic time s ∈ [0, 1]; ``obstacle`` (bool), ``potential`` (finite) on the grid's
    cells and ``length_scale`` δ > 0 as in the module docstring."""

    grid: Grid
    source: np.ndarray
    target: np.ndarray
    time_steps: int = 32
    obstacle: np.ndarray | None = None
    potential: np.ndarray | None = None
    length_scale: float | None = None

    def __post_init__(self) -> None:
        check_box(self.grid)
        shape = tuple(self.grid.shape)
        if self.length_scale is not None:
            delta = float(self.length_scale)
            if not (np.isfinite(delta) and delta > 0):
                raise DomainError("unbalanced.length_scale must be a positive number", ("unbalanced", "length_scale"))
            object.__setattr__(self, "length_scale", delta)
        for name in ("source", "target"):
            density = unit_density(self.grid, getattr(self, name), name)
            if self.length_scale is not None:  # the masses are kept
                density = np.asarray(getattr(self, name), float)
            object.__setattr__(self, name, density)
        if self.obstacle is not None:
            mask = np.asarray(self.obstacle)
            if mask.shape != shape or mask.dtype != bool:
                raise DomainError(f"obstacle must be booleans of the grid's shape {shape}", ("obstacle",))
            for name in ("source", "target"):
                density = getattr(self, name)
                inside = float(density[mask].sum() / density.sum())
                if inside > OBSTACLE_SPILL:
                    raise DomainError(
                        f"the obstacle covers {100 * inside:.3g} % of the {name}'s mass: no mass may be there",
                        ("obstacle",),
                    )
                if inside > 0:  # a tail (a Gaussian's, say) under the obstacle is removed
                    density = np.where(mask, 0.0, density)
                    if self.length_scale is None:
                        density = density / (density.sum() * self.grid.cell_volume)
                    object.__setattr__(self, name, density)
            object.__setattr__(self, "obstacle", mask if mask.any() else None)
            if self.obstacle is not None and self.length_scale is None:
                self._check_regions()
        if self.potential is not None:
            v = np.asarray(self.potential, float)
            if v.shape != shape:
                raise DomainError(f"potential has shape {v.shape}, the grid {shape}", ("potential",))
            if not np.all(np.isfinite(v)):
                raise DomainError("potential must be finite everywhere", ("potential",))
            object.__setattr__(self, "potential", v)
        if int(self.time_steps) < 2:
            # with T = 1 no density is free: the continuity equation alone fixes m (and is
            # overdetermined for IPOPT's formulation)
            raise DomainError("time_steps must be at least 2", ("time_steps",))
        object.__setattr__(self, "time_steps", int(self.time_steps))

    def _check_regions(self) -> None:
        """Balanced mass cannot cross an obstacle: each region of the free cells must hold as
        much of the source's mass as of the target's."""
        from scipy.ndimage import label

        assert self.obstacle is not None
        regions, count = label(~self.obstacle)
        if count < 2:
            return
        cell = self.grid.cell_volume
        for k in range(1, count + 1):
            inside = regions == k
            a, b = float(self.source[inside].sum() * cell), float(self.target[inside].sum() * cell)
            if abs(a - b) > 1e-6:
                raise DomainError(
                    f"the obstacle cuts the box into {count} regions, and one holds {a:.4g} of the source's mass "
                    f"but {b:.4g} of the target's: balanced mass cannot cross the obstacle (unbalanced transport can "
                    "create and destroy it)",
                    ("obstacle",),
                )

    @property
    def unbalanced(self) -> bool:
        return self.length_scale is not None

    @property
    def plain(self) -> bool:
        """No obstacle, potential or unbalanced mass: the W₂ geodesic."""
        return self.obstacle is None and self.potential is None and self.length_scale is None

    def mass(self, density: np.ndarray) -> float:
        return float(density.sum() * self.grid.cell_volume)


@dataclass
class Progress:
    """What a solver reports while it runs (to a ``progress`` callback)."""

    iteration: int
    residual: float
    squared_distance: float
    seconds: float
    #: the iterations it may take at most (all levels together): ``iteration / bound`` is a lower
    #: bound on the share done
    bound: int | None = None


ProgressCallback = Callable[[Progress], None]


@dataclass
class GeodesicResult:
    """A solver's outcome on a :class:`BenamouBrenierProblem`.

    ``density`` is ρ on the T + 1 time faces s_k = k/T, shape (T + 1, *grid.shape), each
    slice with unit mass (unbalanced: the mass it has); ``momentum`` the cell-centred momentum m at the time centres
    s = (k + ½)/T, shape (T, d, *grid.shape). ``squared_distance`` is the discrete
    Benamou–Brenier energy Σ |m|²/ρ · Δx Δs in the grid's units. ``residual`` is the
    solver's relative violation of the discrete continuity equation (see the solver).
    """

    problem: BenamouBrenierProblem
    squared_distance: float
    density: np.ndarray
    momentum: np.ndarray
    converged: bool
    status: str
    iterations: int
    residual: float
    seconds: float
    method: str
    energy_change: float = float("nan")  # relative change of W₂² over the solver's last check
    build_seconds: float = 0.0  # time to build a symbolic problem (IPOPT; 0 when cached)
    history: list[Progress] = field(default_factory=list, repr=False)
    potential_energy: float = 0.0  # ∫∫ V ρ dx ds (0 without a potential); the cost is W² plus this

    @property
    def report(self) -> SolverReport:
        """The solve in the shared vocabulary (:mod:`ocp.core.report`)."""
        return SolverReport.of(
            self.method, self.status, self.iterations, self.seconds - self.build_seconds, self.build_seconds
        )

    def density_at(self, s: float) -> np.ndarray:
        """ρ(·, s) by linear interpolation between time faces."""
        T = self.problem.time_steps
        x = float(np.clip(s, 0.0, 1.0)) * T
        k = min(int(np.floor(x)), T - 1)
        w = x - k
        return (1 - w) * self.density[k] + w * self.density[k + 1]

    def momentum_at(self, s: float) -> np.ndarray:
        """m(·, s), (d, *grid.shape), linear between time centres, constant beyond the first
        and last."""
        T = self.problem.time_steps
        x = float(np.clip(s * T - 0.5, 0.0, T - 1))
        k = min(int(np.floor(x)), T - 2)
        w = x - k
        return (1 - w) * self.momentum[k] + w * self.momentum[k + 1]

    def velocity_at(self, s: float) -> np.ndarray:
        """v(·, s) = m/ρ at the cell centres, (d, *grid.shape); 0 where ρ is below the floor."""
        return self._velocity(self.density_at(s), s)

    def _velocity(self, rho: np.ndarray, s: float) -> np.ndarray:
        dense = rho > DENSITY_FLOOR * float(rho.max())
        return np.where(dense, self.momentum_at(s) / np.where(dense, rho, 1.0), 0.0)

    def frame(self, s: float) -> Frame:
        """ρ(·, s) made non-negative (values below 0, solver noise, set to 0 and the frame
        rescaled to the mass it had: unit mass, or unbalanced the mass the geodesic has at s)
        and v(·, s)."""
        rho = self.density_at(s)
        negative = float(-rho[rho < 0].sum() * self.problem.grid.cell_volume)
        clipped = np.maximum(rho, 0.0)
        clipped *= max(float(rho.sum()), 0.0) / max(float(clipped.sum()), 1e-300)
        return Frame(float(s), clipped, self._velocity(rho, s), negative)

    @property
    def arrays(self) -> tuple[np.ndarray, ...]:
        """The solver's arrays, every frame an interpolation of them."""
        return self.density, self.momentum

    @property
    def negative_mass(self) -> float:
        """The largest mass below 0 in any time face of ``density`` (0 for an exactly
        non-negative solution)."""
        neg = np.where(self.density < 0, -self.density, 0.0)
        return float(neg.reshape(len(neg), -1).sum(axis=1).max() * self.problem.grid.cell_volume)


@dataclass
class Frame:
    """The geodesic at synthetic time s: the density on the grid, the Eulerian velocity, and the
    negative mass clipped."""

    s: float
    density: np.ndarray  # grid.shape, ≥ 0, unit mass (unbalanced: its own)
    velocity: np.ndarray  # (d, *grid.shape)
    negative_mass: float  # the mass that was below 0 before clipping
