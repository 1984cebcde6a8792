"""MINCO minimum-jerk piecewise quintics (Wang et al. 2022, "Geometrically constrained
trajectory optimization for multicopters", Sec. IV), with the adjoint gradient.

A trajectory of ``M`` pieces in R^3. Piece ``i`` (``i = 0..M-1``) is a quintic in local
time ``t in [0, T_i]``::

    p_i(t) = sum_{n=0}^{5} c_{i,n} t^n        c_i in R^{6x3}

Minimum-jerk optimality (s = 3) fixes the structure: the start state (p, v, a), the end
state (p, v, a), the intermediate waypoints ``q_1..q_{M-1}`` (positions at the piece
junctions) and continuity of derivatives 1..4 (velocity .. snap) at every junction
determine the ``6M x 3`` coefficients uniquely through the banded linear system

    A(T) c = b(q, head, tail).

For ``M <= 8`` (a 48x48 system) a dense LU solve is as fast as a banded one, so
:class:`Minco` uses dense LAPACK (getrf / getrs). :meth:`Minco.backward` is the adjoint of the paper's
Eq. (gradient propagation): given dJ/dc and the explicit dJ/dT it returns dJ/dq,
dJ/dT (total), dJ/dhead and dJ/dtail with one extra transposed solve.

Units: whatever the caller uses (here metres and seconds).
"""
from __future__ import annotations

import math

import numpy as np
from scipy.linalg import lapack

N_COEF = 6  # quintic pieces
N_DERIV = 6  # derivative orders 0..5 provided by :func:`basis`

# _FACT[d, n] = n! / (n - d)!  (0 where n < d);  _POW[d, n] = max(n - d, 0)
_FACT = np.array([[math.factorial(n) / math.factorial(n - d) if n >= d else 0.0 for n in range(N_COEF)]
                  for d in range(N_DERIV)])
_POW = np.array([[max(n - d, 0) for n in range(N_COEF)] for d in range(N_DERIV)])


def basis(t: np.ndarray) -> np.ndarray:
    """Derivative bases of the monomials: ``B[..., d, n] = d^d/dt^d t^n`` at times ``t``.

    ``t``: any shape (s). Returns ``[..., 6, 6]`` so that the ``d``-th derivative of a piece is
    ``B[..., d, :] @ c`` (c ``[6, 3]``).
    """
    t = np.asarray(t, dtype=np.float64)
    pw = t[..., None] ** np.arange(N_COEF)
    return _FACT * pw[..., _POW]


_B0 = basis(np.array(0.0))  # [6, 6], derivative bases at t = 0 (d! on the diagonal)


# --- smooth positive time map (Wang et al. 2022, Eq. (57)) ---------------------------------
def tau_to_T(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """C^2 map from unconstrained ``tau`` to positive durations ``T`` (s); returns (T, dT/dtau).

    ``T = tau^2/2 + tau + 1`` for ``tau > 0`` and ``2 / (tau^2 - 2 tau + 2)`` otherwise.
    """
    tau = np.asarray(tau, dtype=np.float64)
    pos = tau > 0
    den = tau * tau - 2.0 * tau + 2.0
    T = np.where(pos, 0.5 * tau * tau + tau + 1.0, 2.0 / den)
    dT = np.where(pos, tau + 1.0, 4.0 * (1.0 - tau) / (den * den))
    return T, dT


def T_to_tau(T: np.ndarray) -> np.ndarray:
    """Inverse of :func:`tau_to_T` (``T > 0``, s)."""
    T = np.asarray(T, dtype=np.float64)
    return np.where(T >= 1.0, np.sqrt(np.maximum(2.0 * T - 1.0, 0.0)) - 1.0,
                    1.0 - np.sqrt(np.maximum(2.0 / T - 1.0, 0.0)))


class Minco:
    """The MINCO map (waypoints, durations, boundary states) -> quintic coefficients.

    Call :meth:`build` with the current decision, then :meth:`backward` for the gradient.
    Layout of the unknowns: ``c[6*i + n]`` is the coefficient of ``t^n`` of piece ``i``.
    Rows of ``A``: 0..2 start p/v/a; for junction ``j = 1..M-1`` six rows at
    ``3 + 6 (j-1)``: ``p_{j-1}(T_{j-1}) = q_j``, then ``p^{(d)}_{j-1}(T_{j-1}) - p^{(d)}_j(0) = 0``
    for ``d = 1..4``, then ``p_j(0) = q_j``; the last 3 rows: end p/v/a.
    """

    def __init__(self, n_pieces: int):
        if n_pieces < 1:
            raise ValueError(f"need at least one piece, got {n_pieces}")
        self.M = int(n_pieces)
        self.A = None
        self.c = None  # [M, 6, 3]
        self.T = None

    def build(self, head: np.ndarray, tail: np.ndarray, q: np.ndarray, T: np.ndarray) -> np.ndarray:
        """Solve for the coefficients.

        head, tail: ``[3, 3]`` rows (p, v, a) at the start / end (world, m, m/s, m/s^2);
        q: ``[M-1, 3]`` intermediate waypoints; T: ``[M]`` piece durations (s, > 0).
        Returns the coefficients ``[M, 6, 3]``.
        """
        M = self.M
        T = np.asarray(T, dtype=np.float64)
        q = np.asarray(q, dtype=np.float64).reshape(M - 1, 3)
        n = 6 * M
        A = np.zeros((n, n))
        b = np.zeros((n, 3))
        A[0, 0], A[1, 1], A[2, 2] = 1.0, 1.0, 2.0
        b[0:3] = head
        BT = basis(T)  # [M, 6, 6]
        for j in range(1, M):
            r, cp, cn = 3 + 6 * (j - 1), 6 * (j - 1), 6 * j
            A[r:r + 5, cp:cp + 6] = BT[j - 1, 0:5]
            A[r + 1:r + 5, cn:cn + 6] = -_B0[1:5]
            A[r + 5, cn] = 1.0
            b[r] = q[j - 1]
            b[r + 5] = q[j - 1]
        A[n - 3:, n - 6:] = BT[M - 1, 0:3]
        b[n - 3:] = tail
        self.A, self.T, self.BT = A, T, BT
        # LAPACK getrf/getrs directly, right-hand side in Fortran order: scipy's lu_solve on a
        # C-ordered RHS is ~1000x slower here when OpenBLAS threads contend for the cores.
        self.lu, self.piv, info = lapack.dgetrf(A)
        if info != 0:
            raise np.linalg.LinAlgError(f"MINCO system singular (info={info}); durations {T}")
        x, info = lapack.dgetrs(self.lu, self.piv, np.asfortranarray(b))
        self.c = np.ascontiguousarray(x).reshape(M, 6, 3)
        return self.c

    def backward(self, g_c: np.ndarray, g_T_explicit: np.ndarray):
        """Adjoint of :meth:`build`.

        g_c: dJ/dc ``[M, 6, 3]``; g_T_explicit: the partial dJ/dT ``[M]`` at fixed c.
        Returns ``(g_q [M-1, 3], g_T [M], g_head [3, 3], g_tail [3, 3])``: total derivatives.
        """
        M = self.M
        n = 6 * M
        G, _ = lapack.dgetrs(self.lu, self.piv, np.asfortranarray(np.reshape(g_c, (n, 3))), trans=1)
        g_q = np.empty((M - 1, 3))
        g_T = np.array(g_T_explicit, dtype=np.float64, copy=True)
        # dA/dT_i c: the rows that evaluate piece i at T_i give p_i^{(d+1)}(T_i)
        Bn = basis(self.T)  # [M, 6, 6]
        deriv = np.einsum("mdn,mnj->mdj", Bn, self.c)  # [M, 6, 3] p_i^{(d)}(T_i)
        for j in range(1, M):
            r = 3 + 6 * (j - 1)
            g_q[j - 1] = G[r] + G[r + 5]
            g_T[j - 1] -= np.sum(G[r:r + 5] * deriv[j - 1, 1:6])
        g_T[M - 1] -= np.sum(G[n - 3:] * deriv[M - 1, 1:4])
        return g_q, g_T, G[0:3].copy(), G[n - 3:].copy()


def jerk_energy(c: np.ndarray, T: np.ndarray):
    """Sum over pieces of the integral of |jerk|^2 (m^2/s^5), and its gradients.

    c: ``[M, 6, 3]``, T: ``[M]``. Returns ``(E, dE/dc [M, 6, 3], dE/dT [M])``.
    """
    T = np.asarray(T, dtype=np.float64)
    T2, T3, T4, T5 = T * T, T ** 3, T ** 4, T ** 5
    Q = np.empty((len(T), 3, 3))
    Q[:, 0, 0] = 36 * T
    Q[:, 0, 1] = Q[:, 1, 0] = 72 * T2
    Q[:, 0, 2] = Q[:, 2, 0] = 120 * T3
    Q[:, 1, 1] = 192 * T3
    Q[:, 1, 2] = Q[:, 2, 1] = 360 * T4
    Q[:, 2, 2] = 720 * T5
    c3 = c[:, 3:6, :]
    Qc = np.einsum("mab,mbj->maj", Q, c3)
    E = float(np.sum(c3 * Qc))
    g_c = np.zeros_like(c)
    g_c[:, 3:6, :] = 2.0 * Qc
    jerk_end = 6 * c[:, 3] + 24 * c[:, 4] * T[:, None] + 60 * c[:, 5] * T2[:, None]
    g_T = np.sum(jerk_end * jerk_end, axis=1)
    return E, g_c, g_T
