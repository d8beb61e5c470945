"""The proximal splitting's per-cell and per-line loops, compiled by numba.

numpy needs a temporary array and a pass over memory for every operation of these loops (the
cubic's Cardano formula is some twenty of them); here each is one pass, in double precision
per element whatever the arrays' precision. Measured on a Duffing horizon at 64²×32 (float32,
one thread, min of repeats): the energy's prox 1.47 → 0.67 ms, the graph projection 3.0 → 1.3 ms,
the continuity projection 2.8 → 2.1 ms (its DCTs stay numpy's), a whole iteration 8.4 → 5.3 ms.

- :func:`cardano_cubes`, :func:`cube_root_guess`, :func:`prox_ratio`, :func:`prox_negative`,
  :func:`scale_rows` — the prox of γ|m|²/f per cell (see :func:`.proximal.prox_energy`).
- :func:`midpoints`, :func:`add_difference`, :func:`add_gradient` — the staggered operators
  along one axis (I U and V − I U, div U, U − D*p), each in one pass.
- :func:`reflect`, :func:`relax` — Douglas–Rachford's vector updates, in one pass each.
- :func:`graph_update` — the graph projection's tridiagonal solve along one axis:
  (Id + I*I) x = I* R on the interior faces, by the Thomas algorithm (the matrix is constant
  and diagonally dominant, tridiag(¼, 3/2, ¼), so no pivoting), x added to those faces.

Arrays are the solver's own views (C order); the caller reshapes them as documented (:func:`view`). Each kernel
is declared with its signatures, in both precisions (:mod:`ocp.core.compiled`).

Threads: every kernel but :func:`prox_negative` (rare cells) takes ``threads``, which share it in
contiguous bands (:func:`threads`: numba's count, re-read at each call, so that a solve follows the
service's share of the cores) when there are more than one, in the iterations' float32 (float64,
the returned iterate's, and one thread run sequentially: :func:`ocp.core.compiled.threaded_kernel`). Measured at 48³ × 32
(float32, min of 7, 2 cores): an iteration's operators 265 ms → 208 on one thread (the cube root
by Newton's method, the divergence, means and residual of the graph projection fused into single
passes) → 129 on two (the loops are memory-bound: two threads gain 1.6×, not 2×).
"""

from __future__ import annotations

import math

import numpy as np
from numba import get_num_threads, njit, prange

from ocp.core.compiled import kernel, threaded_kernel

# written so that LLVM vectorises the loops: no branch but selects, 1-D arrays, no Python
# division checks (error_model), and a/b may become a·(1/b) (fastmath's arcp; not nnan or ninf:
# infinities and NaN keep their meaning)
_FAST = {"nsz", "arcp", "contract"}

#: both precisions the solver runs in (float32 iterations, the float64 iterate returned)
_TYPES = ("float32", "float64")


#: arrays of fewer values run on one thread (a parallel region costs microseconds to start, and
#: 2¹⁶ and 2¹⁸ measured alike at 64² × 32 and 128² × 32; at 48³ × 32 every array is above both)
PARALLEL_VALUES = 1 << 18


def threads(values: int) -> int:
    """The threads of a kernel over ``values`` numbers: numba's current count (which a service
    worker sets per solve and may change between two iterations), 1 below :data:`PARALLEL_VALUES`."""
    return get_num_threads() if values >= PARALLEL_VALUES else 1


def _each(signature: str) -> list[str]:
    """``signature`` for each of :data:`_TYPES` (written with ``{T}``)."""
    return [signature.format(T=t) for t in _TYPES]


def _threaded(signature: str, **options):
    """A kernel of ``signature`` (written with ``{T}``) in both precisions, threaded in float32
    (:func:`ocp.core.compiled.threaded_kernel`)."""
    return threaded_kernel(_each(signature), [signature.format(T="float32")], **options)


@njit(inline="always")
def _band(t: int, threads: int, n: int) -> tuple[int, int]:
    """The t-th of ``threads`` contiguous bands of range(n)."""
    return t * n // threads, (t + 1) * n // threads


# Each parallel kernel hands its bands to an inlined body on slices: a loop over a band's
# computed bounds inside numba's prange is not vectorised (2 z − w at 48³ × 32: 70 ms, on
# slices 14 ms).


@njit(fastmath=_FAST, inline="always")
def _add_square(v, out, first):
    for i in range(v.shape[0]):
        x = float(v[i])
        out[i] = x * x if first else out[i] + x * x


@njit(error_model="numpy", fastmath=_FAST, inline="always")
def _cardano_u3(a, c):
    """Cardano's u³ of g³ − a g² − c = 0 for a ≥ 0, c ≥ 0, without cancellation."""
    a3 = a * a * a * (1.0 / 27.0)
    return a3 + 0.5 * c + math.sqrt(c * (a3 + 0.25 * c))


@njit(error_model="numpy", fastmath=_FAST, inline="always")
def _cubes(f, beta, m2, u3):
    for i in range(f.shape[0]):
        u3[i] = _cardano_u3(max(float(f[i]) + beta, 0.0), 0.5 * beta * float(m2[i]))


@_threaded("void({T}[:, ::1], float64, {T}[::1], float64[::1], int64)", error_model="numpy", fastmath=_FAST)
def cardano_cubes(V: np.ndarray, beta: float, m2: np.ndarray, u3: np.ndarray, threads: int) -> None:
    """Per cell i of V (f, m₁ … m_k by rows): |m̃|² into ``m2``, and Cardano's
    u³ = a³/27 + c/2 + √(c (a³/27 + c/4)) of the cubic g³ − a g² − c = 0 with a = max(f̃ + β, 0),
    c = β|m̃|²/2, in a form without cancellation, into ``u3`` (for :func:`cube_root_guess`)."""
    rows, n = V.shape
    for t in prange(threads):
        lo, hi = _band(t, threads, n)
        m = m2[lo:hi]
        if rows == 1:
            m[:] = 0.0
        for r in range(1, rows):  # (rows as 1-D slices: a 2-D slice's loops are not vectorised)
            _add_square(V[r][lo:hi], m, r == 1)
        _cubes(V[0][lo:hi], beta, m, u3[lo:hi])


#: the cube root's first guess: a double's bits divided by 3 plus this (within 4 %; Newton's
#: method then gets to the last bit in four steps, :func:`prox_ratio`)
_CUBE_ROOT_BITS = 0x2A9F7893782DA1CE


@njit(fastmath=_FAST, inline="always")
def _guess(bits):
    magic = np.uint64(_CUBE_ROOT_BITS)
    for i in range(bits.shape[0]):
        bits[i] = bits[i] // np.uint64(3) + magic


@threaded_kernel(["void(uint64[::1], int64)"], ["void(uint64[::1], int64)"], fastmath=_FAST)
def cube_root_guess(bits: np.ndarray, threads: int) -> None:
    """In place, on the bits of nonnegative doubles x (an array's ``view(np.uint64)``): the bits
    of a guess of ∛x within 4 %. numpy's ``cbrt`` takes 15 ns a value (53 ms at 48³ × 32, three
    quarters of the prox); the guess and four Newton steps vectorise."""
    n = bits.shape[0]
    for t in prange(threads):
        lo, hi = _band(t, threads, n)
        _guess(bits[lo:hi])


@njit(error_model="numpy", fastmath=_FAST, inline="always")
def _ratio(f, beta, m2, u, f_out, ratio):
    negative = 0
    for i in range(f.shape[0]):
        a = float(f[i]) + beta
        c = 0.5 * beta * float(m2[i])
        ap = max(a, 0.0)
        x = _cardano_u3(ap, c)  # (cube_root_guess overwrote it with the guess's bits)
        ui = u[i]
        for _ in range(4):
            ui = (2.0 * ui + x / (ui * ui)) * (1.0 / 3.0)
        ui = ui if x > 0.0 else 0.0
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


@_threaded(
    "int64({T}[:, ::1], float64, {T}[::1], float64[::1], {T}[::1], {T}[::1], int64)",
    error_model="numpy",
    fastmath=_FAST,
)
def prox_ratio(
    V: np.ndarray, beta: float, m2: np.ndarray, u: np.ndarray, f_out: np.ndarray, ratio: np.ndarray, threads: int
) -> int:
    """The prox of (β/2)|m|²/f per cell where f̃ + β ≥ 0: Cardano's u = ∛u³ by four Newton
    steps from the guess in ``u`` (:func:`cube_root_guess`; u³ recomputed as in
    :func:`cardano_cubes`), the cubic's root g = u + a²/(9u) + a/3, polished by one Newton
    step; f = max(g − β, 0) into ``f_out``, m/m̃ = f/g into ``ratio``. Cells with f̃ + β < 0
    are left to :func:`prox_negative`: ``u`` gets a = f̃ + β (negative there, ≥ 0
    elsewhere), and their number is returned. ``f_out`` may be V's first row."""
    n = V.shape[1]
    counts = np.zeros(threads, np.int64)
    for t in prange(threads):
        lo, hi = _band(t, threads, n)
        counts[t] = _ratio(V[0][lo:hi], beta, m2[lo:hi], u[lo:hi], f_out[lo:hi], ratio[lo:hi])
    return int(counts.sum())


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


@njit(fastmath=_FAST, inline="always")
def _scale(v, ratio, out):
    for i in range(v.shape[0]):
        out[i] = v[i] * ratio[i]


@_threaded("void({T}[:, ::1], {T}[::1], {T}[:, ::1], int64)", fastmath=_FAST)
def scale_rows(V: np.ndarray, ratio: np.ndarray, out: np.ndarray, threads: int) -> None:
    """out[r] = V[r] · ratio for the rows r ≥ 1 (the momenta m = (f/g) m̃). ``out`` may be V."""
    n = V.shape[1]
    for t in prange(threads):
        lo, hi = _band(t, threads, n)
        for r in range(1, V.shape[0]):
            _scale(V[r][lo:hi], ratio[lo:hi], out[r][lo:hi])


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
def _sweep(R, given, faces, cp, inv, x, q0, q1) -> None:
    """The Thomas sweeps of :func:`graph_update` for the lines q0 … q1 − 1 of R (n, lines) and
    faces (n + 1, lines) together: faces = given + (0, x, 0); ``x`` scratch of at least
    (n − 1, q1 − q0)."""
    n = R.shape[0]
    m = n - 1
    for q in range(q0, q1):
        x[0, q - q0] = 0.5 * (float(R[0, q]) + float(R[1, q])) * inv[0]
    for j in range(1, m):
        for q in range(q0, q1):
            x[j, q - q0] = (0.5 * (float(R[j, q]) + float(R[j + 1, q])) - 0.25 * x[j - 1, q - q0]) * inv[j]
    for j in range(m - 2, -1, -1):
        for q in range(q0, q1):
            x[j, q - q0] -= cp[j] * x[j + 1, q - q0]
    for q in range(q0, q1):
        faces[0, q] = given[0, q]
        faces[n, q] = given[n, q]
    for j in range(m):
        for q in range(q0, q1):
            faces[j + 1, q] = given[j + 1, q] + x[j, q - q0]


@_threaded(
    "void({T}[:, :, ::1], {T}[:, :, ::1], {T}[:, :, ::1], float64[::1], float64[::1], int64)",
    error_model="numpy",
    fastmath=_FAST,
)
def graph_update(
    R: np.ndarray, given: np.ndarray, faces: np.ndarray, cp: np.ndarray, inv: np.ndarray, threads: int
) -> None:
    """faces = given, plus x on the interior faces faces[:, 1:n, :], with tridiag(¼, 3/2, ¼) x =
    ½(R[:, :-1, :] + R[:, 1:, :]) along axis 1: R of shape (outer, n, inner) on the cells,
    ``faces`` (outer, n + 1, inner) on the faces between them; ``cp``, ``inv`` from
    :func:`thomas_factors` (n − 1). The sweeps run over ``inner`` lines at once, or (inner = 1,
    the last axis) over blocks of ``_BLOCK`` lines: one line's recurrence alone is a chain of
    dependent operations, 5× slower. ``threads`` share the outer index, and (fewer of it than
    threads: the time axis) the inner lines in bands. ``faces`` may be ``given``."""
    outer, n, inner = R.shape
    if n < 2:
        return
    if inner > 1:
        bands = 1 if outer >= threads else (threads + outer - 1) // outer
        x = np.empty((threads, n - 1, inner // bands + 1))
        for t in prange(threads):
            lo, hi = _band(t, threads, outer * bands)
            for item in range(lo, hi):
                p = item // bands
                q0, q1 = _band(item % bands, bands, inner)
                _sweep(R[p], given[p], faces[p], cp, inv, x[t], q0, q1)
    else:
        blocks = (outer + _BLOCK - 1) // _BLOCK
        x = np.empty((threads, n - 1, _BLOCK))
        for t in prange(threads):
            lo, hi = _band(t, threads, blocks)
            for b in range(lo, hi):
                start, stop = b * _BLOCK, min((b + 1) * _BLOCK, outer)
                Rt, gt, ft = R[start:stop, :, 0].T, given[start:stop, :, 0].T, faces[start:stop, :, 0].T
                _sweep(Rt, gt, ft, cp, inv, x[t], 0, stop - start)


@njit(fastmath=_FAST, inline="always")
def _reflect(z, w, out):
    for i in range(z.shape[0]):
        out[i] = 2.0 * z[i] - w[i]


@_threaded("void({T}[::1], {T}[::1], {T}[::1], int64)", fastmath=_FAST)
def reflect(z: np.ndarray, w: np.ndarray, out: np.ndarray, threads: int) -> None:
    """out = 2z − w (Douglas–Rachford's reflection), in one pass."""
    n = z.shape[0]
    for t in prange(threads):
        lo, hi = _band(t, threads, n)
        _reflect(z[lo:hi], w[lo:hi], out[lo:hi])


@njit(fastmath=_FAST | {"reassoc"}, inline="always")
def _relax(w, y, z, alpha):
    total = 0.0
    for i in range(w.shape[0]):
        d = float(y[i]) - float(z[i])
        total += d * d
        w[i] += alpha * d
    return total


@_threaded("float64({T}[::1], {T}[::1], {T}[::1], float64, int64)", fastmath=_FAST | {"reassoc"})
def relax(w: np.ndarray, y: np.ndarray, z: np.ndarray, alpha: float, threads: int) -> float:
    """w += α(y − z) in one pass; returns |y − z|² (the fixed-point residual's square; summed
    in any order, per band)."""
    n = w.shape[0]
    partial = np.zeros(threads)
    for t in prange(threads):
        lo, hi = _band(t, threads, n)
        partial[t] = _relax(w[lo:hi], y[lo:hi], z[lo:hi], alpha)
    return partial.sum()


# The staggered operators along one axis work on a variable as rows (outer, (n + 1)·inner): the
# value of face j at line q of row k is row_k[j·inner + q], so a difference or a mean across a
# cell is the 1-D operation row[i + inner] ∘ row[i] (contiguous, vectorised, for every axis).
# ``threads`` share the rows, or (fewer rows than threads: the time axis) each row's range.


@njit(inline="always")
def _row_band(t: int, threads: int, rows: int, n: int) -> tuple[int, int, int, int]:
    """Thread t's rows k0 … k1 − 1 and range lo … hi − 1 of each: a band of the rows (all of each
    row), or, with fewer rows than threads, every row and a band of range(n)."""
    if rows >= threads:
        k0, k1 = _band(t, threads, rows)
        return k0, k1, 0, n
    lo, hi = _band(t, threads, n)
    return 0, rows, lo, hi


@njit(fastmath=_FAST, inline="always")
def _midpoints(u, v, out, inner, subtract):
    for i in range(out.shape[0]):
        m = 0.5 * (float(u[i]) + float(u[i + inner]))
        out[i] = float(v[i]) - m if subtract else m


@_threaded("void({T}[:, ::1], {T}[:, ::1], {T}[:, ::1], int64, boolean, int64)", fastmath=_FAST)
def midpoints(u: np.ndarray, v: np.ndarray, out: np.ndarray, inner: int, subtract: bool, threads: int) -> None:
    """out = I u, the means of each cell's two faces (rows of (n + 1)·inner → n·inner), or
    with ``subtract`` out = v − I u (``v`` is read only then; ``out`` may be ``v``)."""
    rows, n = out.shape
    for t in prange(threads):
        k0, k1, lo, hi = _row_band(t, threads, rows, n)
        for k in range(k0, k1):
            _midpoints(u[k][lo : hi + inner], v[k][lo:hi], out[k][lo:hi], inner, subtract)


@njit(fastmath=_FAST, inline="always")
def _difference(u, scale, out, inner, first):
    for i in range(out.shape[0]):
        d = scale * (float(u[i + inner]) - float(u[i]))
        out[i] = d if first else out[i] + d


@_threaded("void({T}[:, ::1], float64, {T}[:, ::1], int64, boolean, int64)", fastmath=_FAST)
def add_difference(u: np.ndarray, scale: float, out: np.ndarray, inner: int, first: bool, threads: int) -> None:
    """out += scale · (difference of u across each cell) (rows as :func:`midpoints`): one
    variable's part of div U; ``first``: out = that part (out's values are not read)."""
    rows, n = out.shape
    for t in prange(threads):
        k0, k1, lo, hi = _row_band(t, threads, rows, n)
        for k in range(k0, k1):
            _difference(u[k][lo : hi + inner], scale, out[k][lo:hi], inner, first)


@njit(fastmath=_FAST, inline="always")
def _gradient(u, p, scale, out, inner):
    # the interior faces i = inner … n·inner − 1 of a row; p's cell below is i − inner
    for i in range(p.shape[0] - inner):
        out[i + inner] = float(u[i + inner]) + scale * (float(p[i + inner]) - float(p[i]))


@njit(fastmath=_FAST, inline="always")
def _copy(u, out):
    for i in range(u.shape[0]):
        out[i] = u[i]


@_threaded("void({T}[:, ::1], {T}[:, ::1], float64, {T}[:, ::1], int64, int64)", fastmath=_FAST)
def add_gradient(u: np.ndarray, p: np.ndarray, scale: float, out: np.ndarray, inner: int, threads: int) -> None:
    """out = u − D*p on one variable (rows as :func:`midpoints`: u, out (n + 1)·inner, p on the
    cells n·inner): out = u + scale · (p above − p below) on the interior faces, u's values on
    the two end faces. ``out`` may be ``u``."""
    rows, n = u.shape[0], p.shape[1]
    for t in prange(threads):
        k0, k1, lo, hi = _row_band(t, threads, rows, n - inner)  # the interior faces inner … n − 1, shifted
        for k in range(k0, k1):
            _gradient(u[k][lo : hi + inner], p[k][lo : hi + inner], scale, out[k][lo : hi + inner], inner)
    for k in range(rows):  # the two end faces
        _copy(u[k][:inner], out[k][:inner])
        _copy(u[k][n:], out[k][n:])


def view(a: np.ndarray, shape: tuple[int, ...], written: bool = False) -> np.ndarray:
    """a reshaped for a kernel: a view where the kernel writes through it (``written``: a must
    be C-contiguous), else a contiguous copy if need be."""
    if written and not a.flags.c_contiguous:
        raise ValueError("the compiled kernels write into C-contiguous arrays only")
    return np.ascontiguousarray(a).reshape(shape)
