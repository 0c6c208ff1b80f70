"""The globalisation of the primal-dual active-set method: a proximal augmented Lagrangian.

The block active-set iteration (``active_set.pdas``) is a semismooth Newton method on the
KKT conditions of Eqs. (12)-(13): started near the optimum (the previous trial's active
set) it converges in one or two KKT solves, but from a cold start on a heavily constrained
QP (torque, rate and step rows active together) its block changes can oscillate without
end. This module supplies what it lacks, a method that converges from anywhere: the
proximal method of multipliers with a semismooth Newton inner solver and exact line
search, the globalisation of QPALM (Hermans, Themelis and Pipeleers, Math. Prog. Comp. 2022).

Outer iteration k, with multipliers y_k (OSQP's sign convention), penalties rho_i > 0 and a
proximal weight sigma > 0, minimises (to a tolerance that falls from 1e-4 to 1e-9 relative
over the outer iterations) the convex, piecewise quadratic, C^1 function

    phi(x) = 1/2 x'Hx + g'x + sigma/2 |x - x_k|^2 + sum_i rho_i/2 dist(A_i x + y_k,i / rho_i, [l_i, u_i])^2

by Newton steps d = -(H + sigma I + A_J' diag(rho_J) A_J)^-1 grad phi(x) (J: the rows outside
their interval) with the exact minimiser of phi along d (phi is piecewise quadratic along a
line: its derivative is piecewise linear and increasing, found by sorting the break
points), which ends in finitely many steps; then y_k+1 = rho (A x + y_k / rho - proj) and
rows whose violation did not fall by a quarter get ten times their penalty. An inner
problem not solved within its step budget keeps y_k and x moves on (the multipliers are
only updated from solved inner problems, which keeps the outer iteration convergent). The method
converges for every convex QP with a feasible point; the rows with y_k+1 != 0 and their
sides are handed back to the exact block iteration as its new starting active set, which
finishes the solve (its answer is exact: the KKT system of that set, solved directly).

The Newton matrices are symmetric positive definite; they are factorised by LAPACK's band
Cholesky (dpbtrf) in a reverse Cuthill-McKee order of the pattern of H + A'A fixed per
design (O(p) for the time-banded sparse ILC QP), or densely for dense problems.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

__all__ = ["NewtonMatrix", "proximal_step"]


class NewtonMatrix:
    """Solves (H + sigma I + A_J' diag(rho_J) A_J) d = r for row subsets J of one design.

    Sparse designs: band Cholesky (LAPACK dpbtrf) in a reverse Cuthill-McKee order of the
    pattern of H + A'A, computed once; dense designs: a dense Cholesky.
    """

    def __init__(self, H: Any, A: Any) -> None:
        self.dense = isinstance(H, np.ndarray)
        self.n = int(H.shape[0])
        if self.dense:
            self._H = np.asarray(H, dtype=float)
            self._A = np.asarray(A.toarray() if sp.issparse(A) else A, dtype=float)
            return
        from scipy.sparse.csgraph import reverse_cuthill_mckee

        # H as given (any sparse format), A as CSR (rows are taken): no copy of either when so
        self._H = H if sp.issparse(H) and H.dtype == float else sp.csr_matrix(H, dtype=float)
        self._A = A if sp.issparse(A) and A.format == "csr" and A.dtype == float else sp.csr_matrix(A, dtype=float)
        pattern = (abs(self._H) + abs(self._A.T) @ abs(self._A) + sp.identity(self.n)).tocsr()
        perm = reverse_cuthill_mckee(pattern, symmetric_mode=True)
        self._perm = perm
        self._pos = np.empty(self.n, dtype=np.int64)
        self._pos[perm] = np.arange(self.n)
        coo = pattern.tocoo()
        self.kd = int(np.max(np.abs(self._pos[coo.row] - self._pos[coo.col]), initial=0))

    def solve(self, J: np.ndarray, rho_J: np.ndarray, sigma: float, r: np.ndarray) -> np.ndarray | None:
        """d with (H + sigma I + A_J' diag(rho_J) A_J) d = r, or None if the factorisation fails."""
        if self.dense:
            AJ = self._A[J]
            M = self._H + (AJ.T * rho_J) @ AJ
            M[np.diag_indices_from(M)] += sigma
            try:
                c = sla.cho_factor(M, lower=True, check_finite=False)
            except np.linalg.LinAlgError:
                return None
            return sla.cho_solve(c, r, check_finite=False)
        AJ = self._A[J]
        M = (self._H + AJ.T @ sp.diags(rho_J) @ AJ + sigma * sp.identity(self.n)).tocoo()
        i, j = self._pos[M.row], self._pos[M.col]
        keep = i <= j
        kd = self.kd
        ab = np.zeros((kd + 1, self.n))
        np.add.at(ab, (kd + i[keep] - j[keep], j[keep]), M.data[keep])
        try:
            c = sla.cholesky_banded(ab, lower=False, check_finite=False)
        except np.linalg.LinAlgError:
            return None
        rp = r[self._perm]
        dp = sla.cho_solve_banded((c, False), rp, check_finite=False)
        d = np.empty(self.n)
        d[self._perm] = dp
        return d


def _line_search(c0: float, c1: float, t: np.ndarray, Ad: np.ndarray, rho: np.ndarray, l: np.ndarray,
                 u: np.ndarray) -> float:
    """The tau > 0 where psi'(tau) = c0 + c1 tau + sum_i rho_i Ad_i viol_i(tau) = 0.

    viol_i(tau) = s_i - proj(s_i) with s_i = t_i + tau Ad_i: psi' is increasing and piecewise
    linear, its break points are where an s_i crosses l_i or u_i (a row enters or leaves
    its interval); sorted, cumulated and searched without a loop.
    """
    mov = Ad != 0
    t, Ad, rho, l, u = t[mov], Ad[mov], rho[mov], l[mov], u[mov]
    k2 = rho * Ad ** 2
    above = (t > u) | ((t == u) & (Ad > 0))
    below = ((t < l) | ((t == l) & (Ad < 0))) & ~above
    slope = c1 + float(np.sum(k2[above | below]))
    off = c0 + float(np.sum((rho * Ad * (t - np.where(above, u, 0.0)))[above])) \
        + float(np.sum((rho * Ad * (t - np.where(below, l, 0.0)))[below]))
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        tu = (u - t) / Ad
        tl = (l - t) / Ad
    cu = np.isfinite(tu) & (tu > 0)
    cl = np.isfinite(tl) & (tl > 0)
    su = np.where(Ad > 0, 1.0, -1.0)[cu]          # +1: starts violating u, -1: stops
    sl = np.where(Ad < 0, 1.0, -1.0)[cl]          # +1: starts violating l, -1: stops
    tau_e = np.concatenate([tu[cu], tl[cl]])
    ds = np.concatenate([su * k2[cu], sl * k2[cl]])
    order = np.argsort(tau_e, kind="stable")
    tau_e, ds = tau_e[order], ds[order]
    do = -ds * tau_e
    slopes = slope + np.concatenate([[0.0], np.cumsum(ds)])
    offs = off + np.concatenate([[0.0], np.cumsum(do)])
    starts = np.concatenate([[0.0], tau_e])
    # psi' at the end of each bounded segment k (= at event k, on segment k's line)
    end_vals = offs[:-1] + slopes[:-1] * tau_e
    hit = np.flatnonzero(end_vals >= 0)
    k = int(hit[0]) if hit.size else tau_e.size
    if slopes[k] > 0:
        root = -offs[k] / slopes[k]
        hi = tau_e[k] if k < tau_e.size else np.inf
        return float(min(max(root, starts[k]), hi))
    return float(starts[k]) if offs[k] >= 0 else (float(tau_e[-1]) if tau_e.size else 1.0)


#: An inner problem whose relative gradient is below this and stopped falling is solved (its
#: gradient is at the rounding level of an ill-conditioned H).
STALL_RTOL = 1e-6


def proximal_step(H: Any, g: np.ndarray, A: Any, l: np.ndarray, u: np.ndarray, x: np.ndarray, y: np.ndarray,
                  rho: np.ndarray, sigma: float, newton: NewtonMatrix, *, max_newton: int = 10,
                  grad_rtol: float = 1e-12) -> tuple[np.ndarray, np.ndarray, int, bool]:
    """One outer iteration of the proximal augmented Lagrangian (module docstring) from (x, y).

    Returns (x_new, y_new, Newton steps, inner problem solved). ``grad_rtol``: the inner
    problem is solved until ||grad phi||_inf <= grad_rtol * (||Hx|| + ||g|| + ||A'y||) (a
    piecewise quadratic reaches that in finitely many exact Newton steps), or for at most
    ``max_newton`` steps (then the caller keeps y and continues from x_new).
    """
    xk = x.copy()
    x = x.copy()
    steps = 0
    solved = False
    extra = 0.0                      # added to sigma in the Newton matrix only (a safeguard)
    last_rel = np.inf
    hscale = max(float(np.max(np.abs(H.diagonal() if hasattr(H, "diagonal") else np.diag(H)), initial=0.0)),
                 sigma, 1e-300)
    for _ in range(max_newton):
        steps += 1
        Ax = np.asarray(A @ x).reshape(-1)
        t = Ax + y / rho
        P = np.clip(t, l, u)
        viol = t - P
        yx = rho * viol
        Hx = np.asarray(H @ x).reshape(-1)
        Aty = np.asarray(A.T @ yx).reshape(-1)
        base = Hx + g + sigma * (x - xk)
        grad = base + Aty
        scale = float(np.max(np.abs(Hx), initial=0.0)) + float(np.max(np.abs(g), initial=0.0)) \
            + float(np.max(np.abs(Aty), initial=0.0)) + 1e-300
        rel = float(np.max(np.abs(grad), initial=0.0)) / scale
        # solved: at the tolerance, or at rounding level and no longer falling (ill-conditioned H)
        if rel <= grad_rtol or (rel <= STALL_RTOL and rel >= 0.5 * last_rel):
            solved = True
            break
        last_rel = rel
        # the rows outside their interval, and those on its edge (a line search that stops at a
        # kink leaves a row there, up to rounding: without it, the same direction again)
        edge = 1e-12 * (np.abs(t) + 1.0)
        with np.errstate(invalid="ignore"):
            J = np.flatnonzero((viol != 0) | (np.abs(t - u) <= edge) | (np.abs(t - l) <= edge))
        d = newton.solve(J, rho[J], sigma + extra, -grad)
        if d is None or not np.all(np.isfinite(d)) or not float(d @ grad) < 0:
            # an inaccurate direction (a nearly singular matrix): more proximal weight
            extra = max(100.0 * extra, 1e-8 * hscale)
            if extra > 1e-2 * hscale:
                break
            continue
        Ad = np.asarray(A @ d).reshape(-1)
        Hd = np.asarray(H @ d).reshape(-1)
        c1 = float(d @ Hd) + sigma * float(d @ d)
        c0 = float(d @ base)
        tau = _line_search(c0, c1, t, Ad, rho, l, u)
        if not tau > 0:
            extra = max(100.0 * extra, 1e-8 * hscale)
            if extra > 1e-2 * hscale:
                break
            continue
        x = x + tau * d
    Ax = np.asarray(A @ x).reshape(-1)
    t = Ax + y / rho
    y_new = rho * (t - np.clip(t, l, u))
    return x, y_new, steps, solved
