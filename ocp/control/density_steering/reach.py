"""The least-energy transfers of a linear system over one horizon: Φ, the reachability Gramian and
the affine maps from a path's two ends to its states and inputs."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from ocp.control.feedback import LinearSystem
from ocp.core.linalg import psd_power, rank_tolerance, symmetric
from ocp.errors import DomainError

#: G's eigenvalues below this times its largest are unreachable directions
REACH_TOLERANCE = 1e-10


@dataclass(frozen=True)
class Reach:
    """What the least-energy transfers of one system over one horizon share.

    ``Phi`` (d, d) the free transition to the end, ``G`` (d, d) the reachability Gramian;
    per reported step k (``times`` (N+1,)): ``P[k]``, ``Q[k]`` (d, d) with
    ``x_k = P[k] x_0 + Q[k] (x_N − Φ x_0)``, and ``H[k]`` (m, d) with ``u_k = H[k] (x_N − Φ x_0)``
    (k < N; in continuous time the input at ``times[k]``).

    As a feedback from step k on: ``to_end[k]`` (d, d) the free transition from step k to the end
    and ``to_go[k]`` (m, d), so that ``u_k = to_go[k] (x_N − to_end[k] x_k)`` is the least-energy
    input that carries x_k to x_N over the remaining steps (least squares where they cannot reach
    every state). ``bridge[k]`` (d, d): the covariance of x_k given both ends for unit noise
    (continuous time; zero in discrete time)."""

    Phi: np.ndarray
    G: np.ndarray
    P: np.ndarray
    Q: np.ndarray
    H: np.ndarray
    times: np.ndarray
    R: np.ndarray
    continuous: bool
    to_end: np.ndarray
    to_go: np.ndarray
    bridge: np.ndarray

    @property
    def steps(self) -> int:
        return int(self.H.shape[0])

    def cost(self, x0: np.ndarray, xN: np.ndarray) -> np.ndarray:
        """c(x_0, x_N) row by row: ``x0``, ``xN`` (n, d)."""
        gap = xN - x0 @ self.Phi.T
        return np.einsum("ij,ij->i", gap @ np.linalg.inv(self.G), gap)

    def reduce(self, points: np.ndarray, initial: bool) -> np.ndarray:
        """``G^{-1/2} Φ x`` (initial) or ``G^{-1/2} x`` (target), row by row."""
        root = psd_power(self.G, -0.5)
        return points @ (root @ self.Phi).T if initial else points @ root

    def paths(self, x0: np.ndarray, xN: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The states (N+1, n, d) and inputs (N, n, m) of the transfers ``x0[i] → xN[i]``."""
        gap = xN - x0 @ self.Phi.T
        states = np.einsum("kab,nb->kna", self.P, x0) + np.einsum("kab,nb->kna", self.Q, gap)
        return states, np.einsum("kab,nb->kna", self.H, gap)


def _check_reachable(G: np.ndarray, steps: str) -> None:
    w, v = np.linalg.eigh(symmetric(G))
    bad = w <= max(REACH_TOLERANCE * float(w.max(initial=0.0)), rank_tolerance(w))
    if bad.any():
        directions = np.round(v[:, bad].T, 6).tolist()
        raise DomainError(
            f"the system cannot reach every state {steps}: its reachability Gramian is singular, "
            f"the directions {directions} cannot be steered (add inputs or steps, or change A)",
            ("system",),
        )


def discrete_reach(systems: list[LinearSystem], R: np.ndarray) -> Reach:
    """The :class:`Reach` of ``x_{k+1} = A_k x_k + B_k u_k``, k = 0..N−1."""
    N, d = len(systems), systems[0].A.shape[0]
    Rinv = np.linalg.inv(R)
    # Φ(N, k+1) for k = N−1 .. 0, built backwards
    after = [np.eye(d)] * N
    for k in range(N - 2, -1, -1):
        after[k] = after[k + 1] @ systems[k + 1].A
    Phi = after[0] @ systems[0].A
    G = symmetric(
        sum((after[k] @ systems[k].B @ Rinv @ systems[k].B.T @ after[k].T for k in range(N)), np.zeros((d, d)))
    )
    _check_reachable(G, f"in {N} steps")
    Ginv = np.linalg.inv(G)
    H = np.stack([Rinv @ systems[k].B.T @ after[k].T @ Ginv for k in range(N)])
    P, Q = [np.eye(d)], [np.zeros((d, d))]
    for k, s in enumerate(systems):
        P.append(s.A @ P[-1])
        Q.append(s.A @ Q[-1] + s.B @ H[k])
    # the remaining steps' Gramians, G(N, k) = Σ_{l ≥ k} Φ(N,l+1) B_l R⁻¹ B_lᵀ Φ(N,l+1)ᵀ
    remaining, to_go = np.zeros((d, d)), [np.zeros((len(Rinv), d))] * N
    for k in range(N - 1, -1, -1):
        reach_k = after[k] @ systems[k].B
        remaining = remaining + reach_k @ Rinv @ reach_k.T
        to_go[k] = Rinv @ reach_k.T @ _pinv(remaining)
    to_end = np.stack([after[k] @ systems[k].A for k in range(N)])
    bridge = np.zeros((N + 1, d, d))
    return Reach(
        Phi, G, np.stack(P), np.stack(Q), H, np.arange(N + 1, dtype=float), R, False, to_end, np.stack(to_go), bridge
    )


def _pinv(S: np.ndarray) -> np.ndarray:
    """The pseudo-inverse of a symmetric PSD matrix, eigenvalues below 1e-10 of its largest zero."""
    return np.linalg.pinv(symmetric(S), rcond=REACH_TOLERANCE, hermitian=True)


def _gramian(A: np.ndarray, BRB: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    """e^{At} and ∫₀ᵗ e^{A(t−τ)} BR⁻¹Bᵀ e^{Aᵀ(t−τ)} dτ by one matrix exponential (Van Loan 1978)."""
    d = A.shape[0]
    block = np.block([[-A, BRB], [np.zeros((d, d)), A.T]]) * t
    E = scipy.linalg.expm(block)
    transition = E[d:, d:].T
    return transition, symmetric(transition @ E[:d, d:])


def continuous_reach(A: np.ndarray, B: np.ndarray, R: np.ndarray, horizon: float, steps: int) -> Reach:
    """The :class:`Reach` of ``ẋ = Ax + Bu`` on [0, ``horizon``], reported at ``steps`` + 1 times."""
    d = A.shape[0]
    Rinv = np.linalg.inv(R)
    BRB = B @ Rinv @ B.T
    times = np.linspace(0.0, horizon, steps + 1)
    Phi, G = _gramian(A, BRB, horizon)
    _check_reachable(G, f"in time {horizon:g}")
    Ginv = np.linalg.inv(G)
    P, Q, H, to_end, to_go, bridge = [], [], [], [], [], []
    for t in times:
        e_t, G_t = _gramian(A, BRB, t) if t > 0 else (np.eye(d), np.zeros((d, d)))
        rest = scipy.linalg.expm(A.T * (horizon - t))  # e^{Aᵀ(T−t)}
        P.append(e_t)
        Q.append(G_t @ rest @ Ginv)
        H.append(Rinv @ B.T @ rest @ Ginv)
        to_end.append(rest.T)
        to_go.append(Rinv @ B.T @ rest @ _pinv(G - rest.T @ G_t @ rest))  # G(T, t) = G − e^{A(T−t)} G_t e^{Aᵀ(T−t)}
        bridge.append(symmetric(G_t - Q[-1] @ rest.T @ G_t))
    return Reach(
        Phi,
        G,
        np.stack(P),
        np.stack(Q),
        np.stack(H[:-1]),
        times,
        R,
        True,
        np.stack(to_end[:-1]),
        np.stack(to_go[:-1]),
        np.stack(bridge),
    )
