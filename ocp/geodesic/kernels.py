"""The proximal splitting's per-cell and per-line loops, compiled by numba.

numpy needs a temporary array and a pass over memory for every operation of these loops (the
cubic's Cardano formula is some twenty of them); here each is one pass, in double precision
per element whatever the arrays' precision. Measured on a Duffing horizon at 64²×32 (float32,
one thread, min of repeats): the energy's prox 1.47 → 0.67 ms, the graph projection 3.0 → 1.3 ms,
the continuity projection 2.8 → 2.1 ms (its DCTs stay numpy's), a whole iteration 8.4 → 5.3 ms.

- :func:`cardano_cubes`, :func:`prox_ratio`, :func:`prox_negative` — the prox of γ|m|²/f per
  cell (see :func:`.proximal.prox_energy`), with numpy's cube root between the first two.
- :func:`add_gradient` — the continuity projection's U − D*p along one axis, in one pass.
- :func:`reflect`, :func:`relax` — Douglas–Rachford's vector updates, in one pass each.
- :func:`graph_update` — the graph projection's tridiagonal solve along one axis:
  (Id + I*I) x = I* R on the interior faces, by the Thomas algorithm (the matrix is constant
  and diagonally dominant, tridiag(¼, 3/2, ¼), so no pivoting), x added to those faces.

Arrays are the solver's own views (C order); the caller reshapes them as documented (:func:`view`). Each kernel
is declared with its signatures, in both precisions (:mod:`ocp.core.compiled`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ocp.core.compiled import kernel

# written so that LLVM vectorises the loops: no branch but selects, 1-D arrays, no Python
# division checks (error_model), and a/b may become a·(1/b) (fastmath's arcp; not nnan or ninf:
# infinities and NaN keep their meaning)
_FAST = {"nsz", "arcp", "contract"}

#: both precisions the solver runs in (float32 iterations, the float64 iterate returned)
_TYPES = ("float32", "float64")


def _each(signature: str) -> list[str]:
    """``signature`` for each of :data:`_TYPES` (written with ``{T}``)."""
    return [signature.format(T=t) for t in _TYPES]


@kernel(_each("void({T}[::1], {T}[::1], float64, float64[::1])"), error_model="numpy", fastmath=_FAST)
def cardano_cubes(f: np.ndarray, m2: np.ndarray, beta: float, u3: np.ndarray) -> None:
    """Cardano's u³ = a³/27 + c/2 + √(c (a³/27 + c/4)) of the cubic g³ − a g² − c = 0 with
    a = max(f̃ + β, 0), c = β|m̃|²/2, in a form without cancellation. Its cube root is left to
    numpy: numba's is a libm call per element, 12× slower than numpy's (1.7 against 0.13 ms for
    131 072 values)."""
    for i in range(f.shape[0]):
        a = max(float(f[i]) + beta, 0.0)
        c = 0.5 * beta * float(m2[i])
        a3 = a * a * a * (1.0 / 27.0)
        u3[i] = a3 + 0.5 * c + math.sqrt(c * (a3 + 0.25 * c))


@kernel(
    _each("int64({T}[::1], {T}[::1], float64, float64[::1], {T}[::1], {T}[::1])"), error_model="numpy", fastmath=_FAST
)
def prox_ratio(f: np.ndarray, m2: np.ndarray, beta: float, u: np.ndarray, f_out: np.ndarray, ratio: np.ndarray) -> int:
    """The prox of (β/2)|m|²/f per cell where f̃ + β ≥ 0: the cubic's root g = u + a²/(9u) + a/3
    from Cardano's u (the cube roots of :func:`cardano_cubes`), polished by one Newton step;
    f = max(g − β, 0) into ``f_out``, m/m̃ = f/g into ``ratio``. Cells with f̃ + β < 0 are left
    to :func:`prox_negative`: ``u`` gets a = f̃ + β (negative there, ≥ 0 elsewhere), and their
    number is returned. ``f_out`` may be ``f``."""
    negative = 0
    for i in range(f.shape[0]):
        a = float(f[i]) + beta
        c = 0.5 * beta * float(m2[i])
        ap = max(a, 0.0)
        ui = u[i]
        g = ui + ap * (1.0 / 3.0) + (ap * ap / (9.0 * ui) if ui > 0.0 else 0.0)
        h = g * g * (g - ap) - c
        dh = g * (3.0 * g - 2.0 * ap)
        g -= h / dh if dh > 0.0 else 0.0
        fo = max(g - beta, 0.0)
        ratio[i] = fo / g if g > 0.0 else 0.0
        f_out[i] = fo
        negative += a < 0.0
        u[i] = a
    return negative


@kernel(_each("void({T}[::1], float64, float64[::1], {T}[::1], {T}[::1])"), error_model="numpy")
def prox_negative(m2: np.ndarray, beta: float, a: np.ndarray, f_out: np.ndarray, ratio: np.ndarray) -> None:
    """The cells with a = f̃ + β < 0 (``a`` as :func:`prox_ratio` left it): g > β iff
    β²(β − a) < c, and then g by Newton's method from the upper bound min(c^⅓, √(c/|a|)), which
    decreases to the root (the cubic is convex right of it; from c^⅓ alone the iterates crawl
    where f̃ is far below 0 — an obstacle's cells, a vanishing density), to 4 ulp."""
    for i in range(a.shape[0]):
        ai = a[i]
        if ai >= 0.0:
            continue
        c = 0.5 * beta * float(m2[i])
        f_out[i], ratio[i] = 0.0, 0.0
        if beta * beta * (beta - ai) >= c:
            continue
        g = min(c ** (1.0 / 3.0), math.sqrt(c / -ai))
        for _ in range(100):
            h = g * g * (g - ai) - c
            dh = g * (3.0 * g - 2.0 * ai)
            if dh <= 0.0:
                break
            step = h / dh
            g -= step
            if abs(step) <= 8.9e-16 * max(1.0, g):
                break
        f_out[i] = g - beta
        ratio[i] = (g - beta) / g


@kernel(["UniTuple(float64[::1], 2)(int64)"], error_model="numpy")
def thomas_factors(n: int) -> tuple[np.ndarray, np.ndarray]:
    """For tridiag(¼, 3/2, ¼) of order n: the eliminated super-diagonal c'_j and the pivots'
    inverses 1/(3/2 − ¼ c'_{j−1})."""
    cp = np.empty(max(n, 1))
    inv = np.empty(max(n, 1))
    prev = 0.0
    for j in range(n):
        inv[j] = 1.0 / (1.5 - 0.25 * prev)
        cp[j] = 0.25 * inv[j]
        prev = cp[j]
    return cp, inv


_BLOCK = 32  # lines swept together along the last axis


@njit(error_model="numpy", fastmath=_FAST, inline="always")  # inlined where it is called
def _sweep(R: np.ndarray, faces: np.ndarray, cp: np.ndarray, inv: np.ndarray, x: np.ndarray) -> None:
    """The Thomas sweeps of :func:`graph_update` for the lines of R (n, lines) and faces
    (n + 1, lines) together; ``x`` scratch of at least (n − 1, lines)."""
    n, lines = R.shape
    m = n - 1
    for q in range(lines):
        x[0, q] = 0.5 * (float(R[0, q]) + float(R[1, q])) * inv[0]
    for j in range(1, m):
        for q in range(lines):
            x[j, q] = (0.5 * (float(R[j, q]) + float(R[j + 1, q])) - 0.25 * x[j - 1, q]) * inv[j]
    for j in range(m - 2, -1, -1):
        for q in range(lines):
            x[j, q] -= cp[j] * x[j + 1, q]
    for j in range(m):
        for q in range(lines):
            faces[j + 1, q] += x[j, q]


@kernel(_each("void({T}[:, :, ::1], {T}[:, :, ::1], float64[::1], float64[::1])"), error_model="numpy", fastmath=_FAST)
def graph_update(R: np.ndarray, faces: np.ndarray, cp: np.ndarray, inv: np.ndarray) -> None:
    """faces[:, 1:n, :] += x with tridiag(¼, 3/2, ¼) x = ½(R[:, :-1, :] + R[:, 1:, :]) along
    axis 1: R of shape (outer, n, inner) on the cells, ``faces`` (outer, n + 1, inner) on the
    faces between them; ``cp``, ``inv`` from :func:`thomas_factors` (n − 1). The sweeps run
    over ``inner`` lines at once, or (inner = 1, the last axis) over blocks of ``_BLOCK`` lines:
    one line's recurrence alone is a chain of dependent operations, 5× slower."""
    outer, n, inner = R.shape
    if n < 2:
        return
    if inner > 1:
        x = np.empty((n - 1, inner))
        for p in range(outer):
            _sweep(R[p], faces[p], cp, inv, x)
        return
    x = np.empty((n - 1, _BLOCK))
    for start in range(0, outer, _BLOCK):
        stop = min(start + _BLOCK, outer)
        _sweep(R[start:stop, :, 0].T, faces[start:stop, :, 0].T, cp, inv, x)


@kernel(_each("void({T}[::1], {T}[::1], {T}[::1])"), fastmath=_FAST)
def reflect(z: np.ndarray, w: np.ndarray, out: np.ndarray) -> None:
    """out = 2z − w (Douglas–Rachford's reflection), in one pass."""
    for i in range(z.shape[0]):
        out[i] = 2.0 * z[i] - w[i]


@kernel(_each("float64({T}[::1], {T}[::1], {T}[::1], float64)"), fastmath=_FAST | {"reassoc"})
def relax(w: np.ndarray, y: np.ndarray, z: np.ndarray, alpha: float) -> float:
    """w += α(y − z) in one pass; returns |y − z|² (the fixed-point residual's square; summed
    in any order)."""
    total = 0.0
    for i in range(w.shape[0]):
        d = float(y[i]) - float(z[i])
        total += d * d
        w[i] += alpha * d
    return total


@kernel(_each("void({T}[:, :, ::1], {T}[:, :, ::1], float64, {T}[:, :, ::1])"), error_model="numpy", fastmath=_FAST)
def add_gradient(u: np.ndarray, p: np.ndarray, scale: float, out: np.ndarray) -> None:
    """out = u − D*p on one variable: out[:, j, :] = u[:, j, :] + scale · (p[:, j, :] −
    p[:, j − 1, :]) on the interior faces j = 1 … n − 1, u's values on the two end faces;
    u, out (outer, n + 1, inner), p (outer, n, inner) on the cells. ``out`` may be ``u``."""
    outer, n, inner = p.shape
    for k in range(outer):
        for q in range(inner):
            out[k, 0, q] = u[k, 0, q]
            out[k, n, q] = u[k, n, q]
        for j in range(1, n):
            for q in range(inner):
                out[k, j, q] = float(u[k, j, q]) + scale * (float(p[k, j, q]) - float(p[k, j - 1, q]))


def view(a: np.ndarray, shape: tuple[int, ...], written: bool = False) -> np.ndarray:
    """a reshaped for a kernel: a view where the kernel writes through it (``written``: a must
    be C-contiguous), else a contiguous copy if need be."""
    if written and not a.flags.c_contiguous:
        raise ValueError("the compiled kernels write into C-contiguous arrays only")
    return np.ascontiguousarray(a).reshape(shape)
