"""Problems the tests and the benchmarks share: a spring-coupled chain of masses, random stable
systems, and densities on grids (translate, rescale, one bump into two, disk into ring, and an
anisotropic Gaussian pair with its affine Brenier map)."""

from __future__ import annotations

import numpy as np
from scipy.linalg import expm

from ocp.core.grid import Grid, gaussian_on_grid
from ocp.transport.gaussian import Gaussian, brenier_matrix


def spring_chain(masses: int, dt: float = 0.1, stiffness: float = 1.0, damping: float = 0.1):
    """A chain of unit masses coupled by springs (fixed ends), force on every mass, ZOH at dt.

    State (positions, velocities), n = 2·masses, m = masses."""
    n = 2 * masses
    lap = 2 * np.eye(masses) - np.eye(masses, k=1) - np.eye(masses, k=-1)
    Ac = np.zeros((n, n))
    Ac[:masses, masses:] = np.eye(masses)
    Ac[masses:, :masses] = -stiffness * lap
    Ac[masses:, masses:] = -damping * np.eye(masses)
    Bc = np.vstack([np.zeros((masses, masses)), np.eye(masses)])
    M = expm(np.block([[Ac, Bc], [np.zeros((masses, n + masses))]]) * dt)
    return M[:n, :n], M[:n, n:]


def random_stable(rng: np.random.Generator, n: int, m: int, radius: float = 0.95):
    A = rng.normal(size=(n, n))
    A *= radius / max(abs(np.linalg.eigvals(A)))
    return A, rng.normal(size=(n, m))


def _bump(grid, mean, sd):
    x = grid.centres
    return np.exp(-0.5 * np.sum(((x - mean) / sd) ** 2, axis=1)).reshape(grid.shape)


def geodesic_case(name: str, n: int, d: int = 2):
    """(grid, source, target) on [0, 1]^d with n cells per axis: ``translate`` and ``rescale``
    (Gaussians), ``split`` (one bump into two), ``disk_ring`` (indicators, zero-density
    regions)."""
    grid = Grid((0.0,) * d, (1.0,) * d, (n,) * d)
    if name == "translate":
        return grid, _bump(grid, np.full(d, 0.3), 0.08), _bump(grid, np.full(d, 0.7), 0.08)
    if name == "rescale":
        return grid, _bump(grid, np.full(d, 0.3), 0.06), _bump(grid, np.full(d, 0.65), 0.12)
    if name == "split":
        a, b = np.full(d, 0.25), np.full(d, 0.75)
        a[1:], b[1:] = 0.75, 0.25
        return grid, _bump(grid, np.full(d, 0.5), 0.1), _bump(grid, a, 0.07) + _bump(grid, b, 0.07)
    if name == "disk_ring":
        r = np.linalg.norm(grid.centres - 0.5, axis=1).reshape(grid.shape)
        return grid, (r < 0.2).astype(float), ((r > 0.3) & (r < 0.4)).astype(float)
    raise KeyError(name)


GEODESIC_CASES = ("translate", "rescale", "split", "disk_ring")


#: an anisotropic Gaussian pair on [−1, 1]² (Brenier maps on grids against the closed form)
MAP_SOURCE = Gaussian(np.array([-0.1, 0.05]), np.array([[0.04, 0.01], [0.01, 0.03]]))
MAP_TARGET = Gaussian(np.array([0.15, -0.1]), np.array([[0.03, -0.012], [-0.012, 0.05]]))


def gaussian_map_case(n: int):
    """(grid, source, target): :data:`MAP_SOURCE` and :data:`MAP_TARGET` on [−1, 1]² with n² cells."""
    grid = Grid((-1.0, -1.0), (1.0, 1.0), (n, n))
    return (
        grid,
        gaussian_on_grid(MAP_SOURCE.mean, MAP_SOURCE.cov, grid).values,
        gaussian_on_grid(MAP_TARGET.mean, MAP_TARGET.cov, grid).values,
    )


def affine_map_error_cells(grid, images: np.ndarray) -> float:
    """Largest distance, in cells, of a map on ``grid`` (images (2, *shape)) from the affine
    Brenier map of the :func:`gaussian_map_case` pair over the source's 2σ ellipse."""
    s0, s1 = MAP_SOURCE, MAP_TARGET
    x = grid.centres
    exact = s1.mean + (x - s0.mean) @ brenier_matrix(s0.cov, s1.cov).T
    bulk = np.einsum("ni,ij,nj->n", x - s0.mean, np.linalg.inv(s0.cov), x - s0.mean) < 4
    return float(np.abs(images.reshape(2, -1).T - exact)[bulk].max() / grid.spacing[0])


WALL = {"x": (15 / 32, 17 / 32), "gap": (20 / 32, 24 / 32), "source": (0.25, 0.35), "target": (0.75, 0.35)}
"""A vertical wall across [0, 1]² with one gap above the straight line between the centres."""


def wall_case(n: int, sigma: float = 0.04):
    """(grid, source, target, obstacle, shortest path length): a narrow Gaussian on [0, 1]²
    (n² cells) to be moved across :data:`WALL` through its gap; the centre's shortest path is
    straight segments via the gap's two lower corners."""
    grid = Grid((0.0, 0.0), (1.0, 1.0), (n, n))
    x, y = (grid.centres[:, k].reshape(n, n) for k in range(2))
    (x0, x1), (y0, y1) = WALL["x"], WALL["gap"]
    obstacle = (x > x0) & (x < x1) & ~((y > y0) & (y < y1))

    a, b = np.asarray(WALL["source"]), np.asarray(WALL["target"])
    corners = np.array([[x0, y0], [x1, y0]])
    path = np.linalg.norm(corners[0] - a) + np.linalg.norm(corners[1] - corners[0]) + np.linalg.norm(b - corners[1])
    return grid, _bump(grid, a, sigma), _bump(grid, b, sigma), obstacle, float(path)


class KnownBrenierMap:
    """T = ∇φ with φ(x) = ½ xᵀSx + bᵀx + Σ_k α_k log cosh(w_kᵀx + c_k), S ≻ 0 and α_k > 0, so φ is
    smooth and strictly convex and T is the Brenier map from any source to T♯source; the source is
    a three-component Gaussian mixture (not Gaussian). Seeded: one law per (d, seed)."""

    def __init__(self, d: int, seed: int = 7) -> None:
        r = np.random.default_rng(seed)
        q, _ = np.linalg.qr(r.normal(size=(d, d)))
        self.S = q @ np.diag(r.uniform(0.5, 1.5, d)) @ q.T
        self.W = r.normal(size=(2 * d, d)) / np.sqrt(d) * 1.5
        self.c = r.normal(size=2 * d) * 0.5
        self.alpha = r.uniform(0.5, 1.5, 2 * d)
        self.b = r.normal(size=d) * 0.5
        law = np.random.default_rng(seed + 1000)
        self.centres = law.normal(size=(3, d)) * 1.5
        self.scales = law.uniform(0.5, 1.2, (3, d))

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return x @ self.S + self.b + (self.alpha * np.tanh(x @ self.W.T + self.c)) @ self.W

    def source(self, n: int, seed: int) -> np.ndarray:
        r = np.random.default_rng(seed)
        k = r.integers(0, 3, n)
        return self.centres[k] + r.normal(size=(n, self.centres.shape[1])) * self.scales[k]

    def uvp(self, mapped: np.ndarray, x: np.ndarray) -> float:
        """L2-UVP (Korotin et al. 2021): 100 · E|T̂ − T|² / Var(T♯μ), in %."""
        tx = self(x)
        return float(100 * np.mean(np.sum((mapped - tx) ** 2, axis=1)) / np.sum(np.var(tx, axis=0)))
