"""The two loops of the back-and-forth method that numpy cannot vectorise, compiled by numba.

- :func:`legendre_1d` — the discrete Legendre transform f*(y_i) = max_j (y_i x_j − f_j) of
  values on a uniform axis, in O(n): the lower convex hull of (x_j, f_j), then one sweep of
  the y_i in increasing order (the maximiser moves monotonically along the hull).
  :func:`legendre` applies it along every axis in turn: for a function on a product grid

      u*(y) = max_{x₁} [x₁y₁ + max_{x₂} [x₂y₂ + … − u(x)]],

  so d one-dimensional transforms with a change of sign between them give the d-dimensional
  transform exactly (on the grid, with u = +∞ outside the box).
- :func:`push` — the push-forward of cell masses by a map known at the cell *corners*, with
  the momentum of the same mass (for the Eulerian velocity of a displacement interpolant).
  Each cell is split into k₁ × … × k_d sub-cells, k_a the largest stretch of the cell's edges
  along axis a in cells (at least 1, at most ``max_split``), so that a cell the map stretches
  over several cells still covers them; each sub-cell's centre is mapped by multilinear
  interpolation of the corner images and its mass deposited on the 2^d nearest cell centres
  (cloud in cell), clamped to the box. Every sub-cell deposits weights summing to 1, so the
  total mass is conserved exactly. :func:`push_banded` writes it out for d = 2 and d = 3, in
  bands of the source's rows or slabs shared among numba's threads.

All arrays are flat, C order (axis 0 outermost); ``shape`` gives the grid. Each kernel is declared
with its numba signatures and compiled (or loaded from numba's cache) when this module is imported:
see :mod:`ocp.core.compiled` for why.
"""

from __future__ import annotations

import numpy as np
from numba import get_num_threads, njit, prange

from ocp.core.compiled import kernel

__all__ = ["get_num_threads", "legendre", "legendre_1d", "push", "push_banded"]


@kernel(["void(float64[::1], float64[::1], float64[::1], float64[::1], int64[::1])"])
def legendre_1d(x: np.ndarray, f: np.ndarray, y: np.ndarray, out: np.ndarray, hull: np.ndarray) -> None:
    """out[i] = max_j (y[i] x[j] − f[j]) for increasing x and increasing y; ``hull`` is
    scratch of len(x) ints."""
    n = x.shape[0]
    h = 0
    for j in range(n):
        # keep the lower convex hull of (x, f): drop the last vertex while it lies on or above
        # the segment from the one before it to the new point
        while h >= 2:
            a, b = hull[h - 2], hull[h - 1]
            if (f[b] - f[a]) * (x[j] - x[b]) >= (f[j] - f[b]) * (x[b] - x[a]):
                h -= 1
            else:
                break
        hull[h] = j
        h += 1
    k = 0
    for i in range(y.shape[0]):
        # advance while the next hull edge's slope is below y[i] (the maximiser of y·x − f)
        while k < h - 1:
            a, b = hull[k], hull[k + 1]
            if f[b] - f[a] < y[i] * (x[b] - x[a]):
                k += 1
            else:
                break
        j = hull[k]
        out[i] = y[i] * x[j] - f[j]


#: lines of a strided axis gathered together: one cache line of doubles
BLOCK = 8


@kernel(["void(float64[::1], int64[::1], int64, float64[::1], float64[::1], int64)"], parallel=True)
def _legendre_axis(
    values: np.ndarray, shape: np.ndarray, axis: int, x: np.ndarray, out: np.ndarray, threads: int
) -> None:
    """The 1-D transform along ``axis`` of every line of ``values`` (negated on the way in when
    this is not the first axis transformed — see :func:`legendre`); y on the same axis x. The
    lines are independent: they are shared among ``threads`` of numba's (``NUMBA_NUM_THREADS``,
    which the service's workers set to ``blas_threads``). Along a strided axis, ``BLOCK`` lines
    side by side are gathered and scattered together, a cache line at a time (one line at a time,
    every read is a cache miss: 1.7× the time at 1024²)."""
    n = shape[axis]
    stride = 1
    for a in range(axis + 1, shape.shape[0]):
        stride *= shape[a]
    total = values.shape[0]
    width = BLOCK if stride % BLOCK == 0 else 1
    groups = total // (n * width)  # groups of `width` lines with consecutive inner indices
    for t in prange(threads):
        lines = np.empty((width, n))
        res = np.empty(n)
        hull = np.empty(n, np.int64)
        for gq in range(t * groups // threads, (t + 1) * groups // threads):
            q = gq * width
            outer = q // stride
            inner = q % stride
            base = outer * n * stride + inner
            for j in range(n):
                at = base + j * stride
                for w in range(width):
                    lines[w, j] = values[at + w]
            for w in range(width):
                legendre_1d(x, lines[w], x, res, hull)
                for j in range(n):
                    lines[w, j] = res[j]
            for j in range(n):
                at = base + j * stride
                for w in range(width):
                    out[at + w] = lines[w, j]


@kernel(["float64[::1](float64[::1], int64[::1], float64[::1], int64[::1], int64)"])
def legendre(u: np.ndarray, shape: np.ndarray, axes_flat: np.ndarray, offsets: np.ndarray, threads: int) -> np.ndarray:
    """u*(y) = max_x (x·y − u(x)) on the grid whose axis a has coordinates
    ``axes_flat[offsets[a]:offsets[a + 1]]`` (cell centres), y on the same grid."""
    d = shape.shape[0]
    cur = u.copy()
    tmp = np.empty_like(u)
    for a in range(d - 1, -1, -1):
        if a != d - 1:
            cur = -cur
        _legendre_axis(cur, shape, a, axes_flat[offsets[a] : offsets[a + 1]], tmp, threads)
        cur, tmp = tmp, cur
    return cur


#: the arguments of :func:`push` (mass, corners, shape, lower, spacing, s, max_split, rho,
#: momentum, with_momentum), as numba types
_PUSH = "float64[::1], float64[:, ::1], int64[::1], float64[::1], float64[::1], float64, int64, float64[::1], float64[:, ::1], boolean"


@kernel([f"void({_PUSH})"])
def push(
    mass: np.ndarray,
    corners: np.ndarray,
    shape: np.ndarray,
    lower: np.ndarray,
    spacing: np.ndarray,
    s: float,
    max_split: int,
    rho: np.ndarray,
    momentum: np.ndarray,
    with_momentum: bool,
) -> None:
    """Deposit ``mass`` (per cell) moved by x ↦ (1 − s)x + s T(x) into ``rho`` (per cell, added
    to); with ``with_momentum`` also the moved mass times its displacement T(x) − x into
    ``momentum`` (d × cells, added to). ``corners``: T at the (n_a + 1) corners, (d, corners)."""
    d = shape.shape[0]
    cshape = shape + 1
    cells = mass.shape[0]
    ncorner = 1 << d
    idx = np.empty(d, np.int64)
    k = np.empty(d, np.int64)
    img = np.empty((ncorner, d))
    orig = np.empty((ncorner, d))
    pos = np.empty(d)
    disp = np.empty(d)
    sub_frac = np.empty(d)
    cic_frac = np.empty(d)
    base_i = np.empty(d, np.int64)
    for c in range(cells):
        m = mass[c]
        if m <= 0.0:
            continue
        rem = c
        for a in range(d - 1, -1, -1):
            idx[a] = rem % shape[a]
            rem //= shape[a]
        # the images of the cell's 2^d corners (bit a of the corner number: +1 along axis a)
        for q in range(ncorner):
            flat = 0
            for a in range(d):
                flat = flat * cshape[a] + idx[a] + ((q >> a) & 1)
            for a in range(d):
                x0 = lower[a] + (idx[a] + ((q >> a) & 1)) * spacing[a]
                orig[q, a] = x0
                img[q, a] = corners[a, flat]
        # sub-cells per axis: the longest image edge along that axis, in cells of every axis
        total = 1
        for a in range(d):
            stretch = 0.0
            for q in range(ncorner):
                if (q >> a) & 1 == 0:
                    r = q | (1 << a)
                    for b in range(d):
                        e = abs(s * (img[r, b] - img[q, b]) + (1.0 - s) * (orig[r, b] - orig[q, b])) / spacing[b]
                        if e > stretch:
                            stretch = e
            ka = int(np.ceil(stretch - 1e-9))
            if ka < 1:
                ka = 1
            if ka > max_split:
                ka = max_split
            k[a] = ka
            total *= ka
        w_sub = m / total
        for sub in range(total):
            rem = sub
            for a in range(d - 1, -1, -1):
                sub_frac[a] = ((rem % k[a]) + 0.5) / k[a]
                rem //= k[a]
            # multilinear interpolation of the corner images at the sub-cell's centre
            for a in range(d):
                pos[a] = 0.0
                disp[a] = 0.0
            for q in range(ncorner):
                wq = 1.0
                for a in range(d):
                    wq *= sub_frac[a] if (q >> a) & 1 else 1.0 - sub_frac[a]
                for a in range(d):
                    pos[a] += wq * (s * img[q, a] + (1.0 - s) * orig[q, a])
                    disp[a] += wq * (img[q, a] - orig[q, a])
            # cloud in cell onto the 2^d nearest centres, clamped to the box
            for a in range(d):
                t = (pos[a] - lower[a]) / spacing[a] - 0.5
                i0 = int(np.floor(t))
                f = t - i0
                if i0 < 0:
                    i0 = 0
                    f = 0.0
                elif i0 >= shape[a] - 1:
                    i0 = shape[a] - 1
                    f = 0.0
                base_i[a] = i0
                cic_frac[a] = f
            for q in range(ncorner):
                wq = w_sub
                flat = 0
                skip = False
                for a in range(d):
                    up = (q >> a) & 1
                    if up:
                        if cic_frac[a] == 0.0:
                            skip = True
                            break
                        wq *= cic_frac[a]
                    else:
                        wq *= 1.0 - cic_frac[a]
                    flat = flat * shape[a] + base_i[a] + up
                if skip or wq == 0.0:
                    continue
                rho[flat] += wq
                if with_momentum:
                    for a in range(d):
                        momentum[a, flat] += wq * disp[a]


@kernel([f"void({_PUSH}, int64, int64)"])
def _push_2d_rows(
    mass: np.ndarray,
    corners: np.ndarray,
    shape: np.ndarray,
    lower: np.ndarray,
    spacing: np.ndarray,
    s: float,
    max_split: int,
    rho: np.ndarray,
    momentum: np.ndarray,
    with_momentum: bool,
    first: int,
    last: int,
) -> None:
    """:func:`push_banded` of the source's rows ``first`` ≤ i < ``last``."""
    n0, n1 = shape[0], shape[1]
    c1 = n1 + 1
    l0, l1 = lower[0], lower[1]
    h0, h1 = spacing[0], spacing[1]
    X, Y = corners[0], corners[1]
    for i in range(first, last):
        for j in range(n1):
            m = mass[i * n1 + j]
            if m <= 0.0:
                continue
            q00, q01, q10, q11 = i * c1 + j, i * c1 + j + 1, (i + 1) * c1 + j, (i + 1) * c1 + j + 1
            x0, x1 = l0 + i * h0, l0 + (i + 1) * h0
            y0, y1 = l1 + j * h1, l1 + (j + 1) * h1
            # displaced corners: (1 − s) corner + s T(corner)
            a00, b00 = (1 - s) * x0 + s * X[q00], (1 - s) * y0 + s * Y[q00]
            a01, b01 = (1 - s) * x0 + s * X[q01], (1 - s) * y1 + s * Y[q01]
            a10, b10 = (1 - s) * x1 + s * X[q10], (1 - s) * y0 + s * Y[q10]
            a11, b11 = (1 - s) * x1 + s * X[q11], (1 - s) * y1 + s * Y[q11]
            # stretch along axis 0 (edges q0· → q1·) and axis 1 (edges q·0 → q·1), in cells
            st0 = max(abs(a10 - a00) / h0, abs(b10 - b00) / h1, abs(a11 - a01) / h0, abs(b11 - b01) / h1)
            st1 = max(abs(a01 - a00) / h0, abs(b01 - b00) / h1, abs(a11 - a10) / h0, abs(b11 - b10) / h1)
            k0 = min(max(int(np.ceil(st0 - 1e-9)), 1), max_split)
            k1 = min(max(int(np.ceil(st1 - 1e-9)), 1), max_split)
            w = m / (k0 * k1)
            d00x, d00y = X[q00] - x0, Y[q00] - y0
            d01x, d01y = X[q01] - x0, Y[q01] - y1
            d10x, d10y = X[q10] - x1, Y[q10] - y0
            d11x, d11y = X[q11] - x1, Y[q11] - y1
            for u in range(k0):
                fu = (u + 0.5) / k0
                for v in range(k1):
                    fv = (v + 0.5) / k1
                    w00, w01 = (1 - fu) * (1 - fv), (1 - fu) * fv
                    w10, w11 = fu * (1 - fv), fu * fv
                    px = w00 * a00 + w01 * a01 + w10 * a10 + w11 * a11
                    py = w00 * b00 + w01 * b01 + w10 * b10 + w11 * b11
                    t0 = (px - l0) / h0 - 0.5
                    t1 = (py - l1) / h1 - 0.5
                    i0 = int(np.floor(t0))
                    f0 = t0 - i0
                    if i0 < 0:
                        i0, f0 = 0, 0.0
                    elif i0 >= n0 - 1:
                        i0, f0 = n0 - 1, 0.0
                    j0 = int(np.floor(t1))
                    f1 = t1 - j0
                    if j0 < 0:
                        j0, f1 = 0, 0.0
                    elif j0 >= n1 - 1:
                        j0, f1 = n1 - 1, 0.0
                    e00 = w * (1 - f0) * (1 - f1)
                    e01 = w * (1 - f0) * f1
                    e10 = w * f0 * (1 - f1)
                    e11 = w * f0 * f1
                    p = i0 * n1 + j0
                    rho[p] += e00
                    if f1 > 0.0:
                        rho[p + 1] += e01
                    if f0 > 0.0:
                        rho[p + n1] += e10
                        if f1 > 0.0:
                            rho[p + n1 + 1] += e11
                    if with_momentum:
                        dx = w00 * d00x + w01 * d01x + w10 * d10x + w11 * d11x
                        dy = w00 * d00y + w01 * d01y + w10 * d10y + w11 * d11y
                        momentum[0, p] += e00 * dx
                        momentum[1, p] += e00 * dy
                        if f1 > 0.0:
                            momentum[0, p + 1] += e01 * dx
                            momentum[1, p + 1] += e01 * dy
                        if f0 > 0.0:
                            momentum[0, p + n1] += e10 * dx
                            momentum[1, p + n1] += e10 * dy
                            if f1 > 0.0:
                                momentum[0, p + n1 + 1] += e11 * dx
                                momentum[1, p + n1 + 1] += e11 * dy


@kernel([f"void({_PUSH}, int64, int64)"])
def _push_3d_slabs(
    mass: np.ndarray,
    corners: np.ndarray,
    shape: np.ndarray,
    lower: np.ndarray,
    spacing: np.ndarray,
    s: float,
    max_split: int,
    rho: np.ndarray,
    momentum: np.ndarray,
    with_momentum: bool,
    first: int,
    last: int,
) -> None:
    """:func:`push_banded` of the source's slabs ``first`` ≤ i < ``last``. Corner q of cell (i, j, jj)
    is (i + q₂, j + q₁, jj + q₀) for the bits q₂q₁q₀ of q; P its displaced position, D its displacement."""
    n1, n2 = shape[1], shape[2]
    c1, c2 = n1 + 1, n2 + 1
    inv = 1.0 / spacing
    P, D, wq = np.empty((8, 3)), np.empty((8, 3)), np.empty(8)
    k = np.empty(3, np.int64)
    disp, base, frac = np.empty(3), np.empty(3, np.int64), np.empty(3)
    for i in range(first, last):
        for j in range(n1):
            for jj in range(n2):
                m = mass[(i * n1 + j) * n2 + jj]
                if m <= 0.0:
                    continue
                for q in range(8):
                    ci, cj, cl = i + (q >> 2), j + ((q >> 1) & 1), jj + (q & 1)
                    flat = (ci * c1 + cj) * c2 + cl
                    x = (lower[0] + ci * spacing[0], lower[1] + cj * spacing[1], lower[2] + cl * spacing[2])
                    for a in range(3):
                        D[q, a] = corners[a, flat] - x[a]
                        P[q, a] = x[a] + s * D[q, a]
                # sub-cells along axis a: the longest image of the cell's edges along a, in cells
                total = 1
                for a in range(3):
                    bit = 4 >> a
                    stretch = 0.0
                    for q in range(8):
                        if q & bit == 0:
                            for b in range(3):
                                stretch = max(stretch, abs(P[q | bit, b] - P[q, b]) * inv[b])
                    k[a] = min(max(int(np.ceil(stretch - 1e-9)), 1), max_split)
                    total *= k[a]
                w = m / total
                for u in range(k[0]):
                    fu = (u + 0.5) / k[0]
                    for v in range(k[1]):
                        fv = (v + 0.5) / k[1]
                        for t in range(k[2]):
                            ft = (t + 0.5) / k[2]
                            for q in range(8):
                                wq[q] = (
                                    (fu if q & 4 else 1.0 - fu)
                                    * (fv if q & 2 else 1.0 - fv)
                                    * (ft if q & 1 else 1.0 - ft)
                                )
                            for a in range(3):
                                pa, da = 0.0, 0.0
                                for q in range(8):
                                    pa += wq[q] * P[q, a]
                                    da += wq[q] * D[q, a]
                                disp[a] = da
                                # cloud in cell onto the 8 nearest centres, clamped to the box
                                c = (pa - lower[a]) * inv[a] - 0.5
                                b0 = int(np.floor(c))
                                f = c - b0
                                if b0 < 0:
                                    b0, f = 0, 0.0
                                elif b0 >= shape[a] - 1:
                                    b0, f = shape[a] - 1, 0.0
                                base[a], frac[a] = b0, f
                            for q in range(8):
                                e = w
                                up0, up1, up2 = q >> 2, (q >> 1) & 1, q & 1
                                if (up0 and frac[0] == 0.0) or (up1 and frac[1] == 0.0) or (up2 and frac[2] == 0.0):
                                    continue
                                e *= frac[0] if up0 else 1.0 - frac[0]
                                e *= frac[1] if up1 else 1.0 - frac[1]
                                e *= frac[2] if up2 else 1.0 - frac[2]
                                if e == 0.0:
                                    continue
                                p = ((base[0] + up0) * n1 + base[1] + up1) * n2 + base[2] + up2
                                rho[p] += e
                                if with_momentum:
                                    for a in range(3):
                                        momentum[a, p] += e * disp[a]


@njit(inline="always")
def _push_band(mass, corners, shape, lower, spacing, s, max_split, rho, momentum, with_momentum, first, last):
    """The written-out push of the source's rows (d = 2) or slabs (d = 3) ``first`` ≤ i < ``last``."""
    if shape.shape[0] == 2:
        _push_2d_rows(mass, corners, shape, lower, spacing, s, max_split, rho, momentum, with_momentum, first, last)
    else:
        _push_3d_slabs(mass, corners, shape, lower, spacing, s, max_split, rho, momentum, with_momentum, first, last)


@kernel([f"void({_PUSH}, int64)"], parallel=True)
def push_banded(
    mass: np.ndarray,
    corners: np.ndarray,
    shape: np.ndarray,
    lower: np.ndarray,
    spacing: np.ndarray,
    s: float,
    max_split: int,
    rho: np.ndarray,
    momentum: np.ndarray,
    with_momentum: bool,
    threads: int,
) -> None:
    """:func:`push` written out for d = 2 and d = 3 (at 256² 3× faster than the general loop; at 48³
    2×); the source's rows or slabs in as many bands as ``threads``, each deposited into its own
    buffer (a deposit lands anywhere), the buffers summed."""
    if threads <= 1:
        _push_band(mass, corners, shape, lower, spacing, s, max_split, rho, momentum, with_momentum, 0, shape[0])
        return
    bands = np.zeros((threads, rho.shape[0]))
    moments = np.zeros((threads, momentum.shape[0], momentum.shape[1]))
    for t in prange(threads):
        lo, hi = t * shape[0] // threads, (t + 1) * shape[0] // threads
        _push_band(mass, corners, shape, lower, spacing, s, max_split, bands[t], moments[t], with_momentum, lo, hi)
    for t in range(threads):
        rho += bands[t]
        if with_momentum:
            momentum += moments[t]


@kernel(["void(float64[:, ::1], float64, float64, float64[:, :, ::1])"])
def corner_map_2d(u: np.ndarray, h0: float, h1: float, out: np.ndarray) -> None:
    """∇u at the cell corners of a 2-D grid, ``out`` (2, n0 + 1, n1 + 1): along each axis the
    difference of the two cells across the corner, averaged over the two such pairs beside it
    (one at the box's faces), extrapolated linearly to the faces — ``_Grid.corner_map`` of
    :mod:`.bfm` in one pass (its numpy form costs 20 ms at 1024², a tenth of an iteration)."""
    n0, n1 = u.shape
    # g0: differences along axis 0 at the faces between rows, extrapolated: (n0 + 1) × n1
    g0 = np.empty((n0 + 1, n1))
    for i in range(1, n0):
        for j in range(n1):
            g0[i, j] = (u[i, j] - u[i - 1, j]) / h0
    for j in range(n1):
        if n0 >= 3:
            g0[0, j] = 2 * g0[1, j] - g0[2, j]
            g0[n0, j] = 2 * g0[n0 - 1, j] - g0[n0 - 2, j]
        else:
            g0[0, j] = g0[1, j]
            g0[n0, j] = g0[n0 - 1, j]
    g1 = np.empty((n0, n1 + 1))
    for i in range(n0):
        for j in range(1, n1):
            g1[i, j] = (u[i, j] - u[i, j - 1]) / h1
        if n1 >= 3:
            g1[i, 0] = 2 * g1[i, 1] - g1[i, 2]
            g1[i, n1] = 2 * g1[i, n1 - 1] - g1[i, n1 - 2]
        else:
            g1[i, 0] = g1[i, 1]
            g1[i, n1] = g1[i, n1 - 1]
    # the mean of the two neighbours across the other axis (the edge value repeated at the faces)
    for i in range(n0 + 1):
        for j in range(n1 + 1):
            a = j - 1 if j > 0 else 0
            b = j if j < n1 else n1 - 1
            out[0, i, j] = 0.5 * (g0[i, a] + g0[i, b])
    for i in range(n0 + 1):
        a = i - 1 if i > 0 else 0
        b = i if i < n0 else n0 - 1
        for j in range(n1 + 1):
            out[1, i, j] = 0.5 * (g1[a, j] + g1[b, j])
