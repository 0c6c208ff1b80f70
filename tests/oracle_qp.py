"""An exact solve of a small dense QP, written here independently of the project's QP layer.

min 1/2 x'Hx + g'x subject to l <= Ax <= u by a primal active-set method whose KKT systems are
solved with iterative refinement in extended precision (``numpy.longdouble``), and a KKT
check at tight relative tolerance. The accuracy tests compare every backend with it.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla

EPS = np.finfo(float).eps
LD = np.longdouble


def _kkt_solve(H, AW, rhs_x, rhs_c, steps=12):
    """[H AW'; AW 0] [x; y] = [rhs_x; rhs_c]: LU in double, residuals in extended precision."""
    n, k = H.shape[0], AW.shape[0]
    K = np.zeros((n + k, n + k))
    K[:n, :n], K[:n, n:], K[n:, :n] = H, AW.T, AW
    rhs = np.concatenate([rhs_x, rhs_c])
    lu = sla.lu_factor(K)
    sol = sla.lu_solve(lu, rhs).astype(LD)
    K_ld, rhs_ld = K.astype(LD), rhs.astype(LD)
    for _ in range(steps):
        sol = sol + sla.lu_solve(lu, (rhs_ld - K_ld @ sol).astype(float)).astype(LD)
    return sol[:n], sol[n:]


def exact_qp(H, g, A, l, u, max_iter=2000):
    """min 1/2 x'Hx + g'x s.t. l <= Ax <= u by the primal active-set method from x = 0 (feasible).

    Returns (x, y) with OSQP's sign convention (y > 0 at an upper bound).
    """
    n, m = H.shape[0], A.shape[0]
    A_ld = A.astype(LD)
    row_size = np.abs(A).sum(axis=1)
    bmag = np.abs(l) + np.abs(u)
    assert np.all(l <= 1e-12 * bmag) and np.all(u >= -1e-12 * bmag), "x = 0 must be feasible"
    x = np.zeros(n, dtype=LD)
    work: list[tuple[int, int]] = []                       # (row, +1 upper / -1 lower)
    for _ in range(max_iter):
        rows = [i for i, _ in work]
        b = np.array([u[i] if side > 0 else l[i] for i, side in work])
        xw, lam = _kkt_solve(H, A[rows] if rows else np.zeros((0, n)), -g, b)
        Axw = A_ld @ xw
        tol = 1e-18 * (row_size * float(np.max(np.abs(xw))) + bmag)
        free = np.ones(m, dtype=bool)
        free[rows] = False
        over, under = free & (Axw > u + tol), free & (Axw < l - tol)
        if not (over.any() or under.any()):
            x = xw
            signed = lam * np.array([side for _, side in work], dtype=float)
            if not np.any(signed < -1e-15 * float(np.max(np.abs(lam), initial=0.0))):
                y = np.zeros(m)
                y[rows] = lam.astype(float)
                return x.astype(float), y
            work.pop(int(np.argmin(signed)))
            continue
        Ax, Ap = A_ld @ x, Axw - A_ld @ x
        alpha, block = LD(1.0), None
        for i in np.flatnonzero(over | under):
            bound, side = (u[i], 1) if over[i] else (l[i], -1)
            a = (bound - Ax[i]) / Ap[i]
            if a < alpha:
                alpha, block = max(a, LD(0.0)), (int(i), side)
        x = x + alpha * (xw - x)
        work.append(block)
    raise AssertionError("the exact solve did not converge")


def kkt_holds(H, g, A, l, u, x, y, limit: float = 115.0) -> str:
    """'' if (x, y) satisfies the KKT conditions at tight relative tolerances, else what fails."""
    Hx, Ax, Aty = H @ x, A @ x, A.T @ y
    scale = max(np.max(np.abs(g)), np.max(np.abs(Hx)), np.max(np.abs(Aty)))
    stat = np.max(np.abs(Hx + g + Aty)) / scale
    viol = np.max(np.maximum(np.maximum(l - Ax, Ax - u), 0.0))
    ymax = max(np.max(np.abs(y)), 1e-300)
    slack = np.where(y > 0, u - Ax, np.where(y < 0, Ax - l, 0.0))
    comp = np.max(np.abs(y) / ymax * np.abs(slack))
    bad = []
    if not stat <= 1e-10:
        bad.append(f"stationarity {stat:.1e}")
    if not viol <= 1e-12 * 2 * limit:
        bad.append(f"violation {viol:.1e}")
    if not comp <= 1e-10 * 2 * limit:
        bad.append(f"complementarity {comp:.1e}")
    return ", ".join(bad)
