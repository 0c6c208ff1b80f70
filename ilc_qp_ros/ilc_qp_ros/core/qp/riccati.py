"""Compiled Riccati recursion of a time-staged linear-quadratic problem with weighted stage rows.

The one kernel behind both solves of the staged backend (``stage_kkt``, ``stage_ipm``): the
equality-constrained QP

    min 1/2 v'(H + A_I' D A_I) v + f'v   s.t.   x_{t+1} = A_t x_t + B_t r_t  (x_0 = 0)

over v = [r_0..r_{p-1}; x_1..x_K], H separable in the stages (Q_t on x_t, R_t on r_t, S_t on
r_t x x_t), each weighted row i written on its stage as G_i x_t + F_i r_t (through the
dynamics) with weight d_i >= 0. Dynamic programming, backwards: the cost-to-go 1/2 x'V_t x,
at each stage with an input

    Huu = R_t + F'DF + B'V B,   Hux = S_t + F'DG + B'V A,   K_t = -Huu^-1 Hux,
    V_t = Q_t + G'DG + A'V A + Hux' K_t;

then the linear term backwards and the states forwards. O(K (n^3 + n^2 m)) flops in
``numba``-compiled loops over the samples (each n x n product a BLAS call): about 0.1 s for
6 joints x 5,000 samples (n = 24, m = 6). The first call compiles the kernels (a few seconds;
``cache=True`` keeps them for the next process).
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["lq_factor", "lq_solve"]


@numba.njit(cache=True)
def _chol_inv(h: np.ndarray) -> tuple[np.ndarray, bool]:
    """Inverse of a symmetric positive definite m x m matrix by Cholesky (False: not positive definite)."""
    m = h.shape[0]
    L = np.zeros((m, m))
    for j in range(m):
        s = h[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return L, False
        L[j, j] = np.sqrt(s)
        for i in range(j + 1, m):
            s = h[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / L[j, j]
    Li = np.zeros((m, m))                      # L^-1, lower triangular
    for j in range(m):
        Li[j, j] = 1.0 / L[j, j]
        for i in range(j + 1, m):
            s = 0.0
            for k in range(j, i):
                s -= L[i, k] * Li[k, j]
            Li[i, j] = s / L[i, i]
    return np.ascontiguousarray(Li.T) @ Li, True


@numba.njit(cache=True)
def lq_factor(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, S: np.ndarray, G: np.ndarray,
              F: np.ndarray, d: np.ndarray, p: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    """Gains of the problem in the module docstring: (Ku (p, m, n), Huu^-1 (p, m, m), A + B Ku (K, n, n), ok).

    A (K, n, n), B (K, n, m), Q (K+1, n, n), R (K, m, m), S (K, m, n); G (K, a, n), F (K, a, m) the
    rows of each stage (padded), d (K, a) their weights (0 on padding). A Huu that rounding made indefinite
    (huge weights) is inverted by LU (LinAlgError if singular); ok is False when one is not finite.
    """
    K, n = A.shape[0], A.shape[1]
    m = B.shape[2]
    a = G.shape[1]
    Ku = np.zeros((p, m, n))
    Hinv = np.zeros((p, m, m))
    Acl = A.copy()
    V = Q[K].copy()
    GD = np.empty((n, a))
    FD = np.empty((m, a))
    for t in range(K - 1, -1, -1):
        At = A[t]
        VA = V @ At
        for i in range(n):
            for j in range(a):
                GD[i, j] = G[t, j, i] * d[t, j]
        Vn = Q[t] + GD @ G[t] + At.T.copy() @ VA
        if t < p:
            Bt = B[t]
            for i in range(m):
                for j in range(a):
                    FD[i, j] = F[t, j, i] * d[t, j]
            BV = Bt.T.copy() @ V
            huu = R[t] + FD @ F[t] + BV @ Bt
            huu = 0.5 * (huu + huu.T)
            hux = S[t] + FD @ G[t] + BV @ At
            hi, ok = _chol_inv(huu)
            if not ok:       # positive definite in exact arithmetic; rounding (huge row weights) can spoil it
                if not np.all(np.isfinite(huu)):
                    return Ku, Hinv, Acl, False
                hi = np.ascontiguousarray(np.linalg.inv(huu))      # LinAlgError if exactly singular
            k = -(hi @ hux)
            Ku[t] = k
            Hinv[t] = hi
            Vn += hux.T.copy() @ k
            Acl[t] = At + Bt @ k
        V = 0.5 * (Vn + Vn.T)
    return Ku, Hinv, Acl, True


@numba.njit(cache=True)
def lq_solve(A: np.ndarray, B: np.ndarray, Ku: np.ndarray, Hinv: np.ndarray, Acl: np.ndarray, fr: np.ndarray,
             fx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(r (p, m), x (K+1, n), x_0 = 0) minimising the factored problem with linear term f = [fr (p, m); fx_1..K]
    (fx (K+1, n), fx[0] unused): the adjoint w_t = fx_t + A_t'w_{t+1} + Ku_t'h_t, h_t = fr_t + B_t'w_{t+1},
    backwards; r_t = Ku_t x_t - Huu_t^-1 h_t and the states forwards (explicit loops: O(K n^2), no
    temporaries)."""
    K, n = A.shape[0], A.shape[1]
    p, m = Ku.shape[0], B.shape[2]
    kk = np.zeros((p, m))
    w = fx[K].copy()
    wn = np.empty(n)
    hu = np.empty(m)
    for t in range(K - 1, 0, -1):
        for j in range(n):
            s = fx[t, j]
            for i in range(n):
                s += w[i] * A[t, i, j]
            wn[j] = s
        if t < p:
            for j in range(m):
                s = fr[t, j]
                for i in range(n):
                    s += w[i] * B[t, i, j]
                hu[j] = s
            for j in range(m):
                s = 0.0
                for i in range(m):
                    s -= Hinv[t, j, i] * hu[i]
                kk[t, j] = s
            for j in range(n):
                s = wn[j]
                for i in range(m):
                    s += hu[i] * Ku[t, i, j]
                wn[j] = s
        w, wn = wn, w
    if p > 0:
        for j in range(m):
            s = fr[0, j]
            for i in range(n):
                s += w[i] * B[0, i, j]
            hu[j] = s
        for j in range(m):
            s = 0.0
            for i in range(m):
                s -= Hinv[0, j, i] * hu[i]
            kk[0, j] = s
    x = np.zeros((K + 1, n))
    r = np.zeros((p, m))
    for t in range(K):
        M = Acl[t] if t < p else A[t]
        for i in range(n):
            s = 0.0
            for j in range(n):
                s += M[i, j] * x[t, j]
            x[t + 1, i] = s
        if t < p:
            for i in range(m):
                s = kk[t, i]
                for j in range(n):
                    s += Ku[t, i, j] * x[t, j]
                r[t, i] = s
            for i in range(n):
                s = 0.0
                for j in range(m):
                    s += B[t, i, j] * kk[t, j]
                x[t + 1, i] += s
    return r, x
