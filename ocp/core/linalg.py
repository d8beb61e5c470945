"""Small dense linear algebra shared by the closed forms.

Symmetric square roots are computed by an eigendecomposition (``numpy.linalg.eigh``),
which is exact up to rounding for symmetric positive semidefinite input and, unlike
``scipy.linalg.sqrtm``, never returns complex parts for singular matrices.
"""

from __future__ import annotations

import numpy as np


def rank_tolerance(eigenvalues: np.ndarray) -> float:
    """Eigenvalues at or below this are zero: ``d · eps · λ_max`` (numpy's matrix_rank rule)."""
    top = float(np.max(np.abs(eigenvalues), initial=0.0))
    return eigenvalues.size * np.finfo(float).eps * top


def symmetric(matrix: np.ndarray) -> np.ndarray:
    """(M + Mᵀ)/2 of a square matrix."""
    return 0.5 * (matrix + matrix.T)


def psd_power(matrix: np.ndarray, power: float) -> np.ndarray:
    """``S^p`` of a symmetric PSD matrix; for ``p < 0`` the Moore–Penrose power.

    Eigenvalues below :func:`rank_tolerance` are treated as exact zeros (and stay zero
    for negative powers), so ``psd_power(S, -0.5)`` is ``(S⁺)^½``.
    """
    w, v = np.linalg.eigh(symmetric(matrix))
    tol = rank_tolerance(w)
    keep = w > tol
    powered = np.zeros_like(w)
    powered[keep] = w[keep] ** power
    return symmetric((v * powered) @ v.T)


def psd_rank(matrix: np.ndarray) -> int:
    """Eigenvalues of the symmetric part above :func:`rank_tolerance`."""
    w = np.linalg.eigvalsh(symmetric(matrix))
    return int(np.sum(w > rank_tolerance(w)))
