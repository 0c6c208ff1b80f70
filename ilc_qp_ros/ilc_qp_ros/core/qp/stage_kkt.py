"""KKT systems of a time-staged QP solved by a Riccati recursion: the exact active-set solves at scale.

The sparse formulation of a time-varying multi-joint trial (``core.sparse_ltv``) has the
variables v = [r (p*m); x_1 .. x_K (K*n)] and, first among its rows, the dynamics
x_{t+1} - A_t x_t - B_t r_t = c_t (t = 0..K-1, x_0 = 0, r_t absent for t >= p). A KKT
system of the active-set method (``active_set``) for a working set W,

    [H  A_W'] [v]   [f]
    [A_W  0 ] [y] = [b],

is then a linear-quadratic optimal-control problem with equality constraints. When H is
separable in the stages (blocks on (r_t, x_t)) and every active inequality row involves one
stage only once x_{t+1} is written through the dynamics (limit rows on x_{t+1}, rate rows on
x_{t+1} and x_t, step rows on r_t: the rows of a lagged actuator's torque), dynamic
programming solves it exactly: backwards, the cost-to-go 1/2 x'P_t x - p_t'x and at each
stage the small KKT system of the inputs r_t and that stage's active rows (F_t r_t = beta -
G_t x_t, F_t of full row rank); forwards, the states. The dynamics multipliers follow from
the state stationarity rows by one banded triangular solve. That costs O(K (n + m)^3) with
dense n x n blocks -- a general banded LU of the same matrix costs O(K (2n + m + a)^3)
(about 4.5 s and 1.1 GB for 6 joints x 5,000 samples, n = 24; the recursion ~0.3 s and
~0.1 GB).

Systems outside that structure (a stage with more active rows than inputs, dependent rows,
rows with feedthrough across stages, a non-separable H) go to a general sparse LU (SuperLU,
minimum-degree order on A'+A) and, if that fails, to ``active_set.KKTSolver``. Every answer
is refined against the exact matrix and returned only if it solves it: exactness is the
caller's (``verify``'s acceptance rule) as for every KKT solve.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.linalg import lapack

from .active_set import KKTSolver
from .interface import QPData, QPSetupError

__all__ = ["RANK_RTOL", "StageKKT"]

#: Singular values of a stage's rows (their input part) below this fraction of the largest
#: count as zero: those combinations of the rows are moved to the stage before.
RANK_RTOL = 1e-9


class StageKKT:
    """Solves the KKT systems of one time-staged QP (module docstring); a drop-in ``KKTSolver``.

    Args:
        data: the QP's fixed data (H (n_var, n_var), A (rows, n_var), sparse).
        A: (K, n, n), B: (K, n, m): the dynamics x_{t+1} = A[t] x_t + B[t] r_t (B[t] unused for t >= p).
        p: stages with an input (r_0 .. r_{p-1}).
        general: solve the systems outside the structure (or that the recursion solves inaccurately)
            by the general solvers; else ``solve`` returns None for them.

    ``usable`` is False when H or the first K*n rows of A do not have the staged structure
    (then every solve goes to the general solvers). ``fast_solves`` / ``general_solves``
    count which path answered.
    """

    def __init__(self, data: QPData, A: np.ndarray, B: np.ndarray, p: int, *, general: bool = True) -> None:
        self.data = data
        self.use_general = bool(general)
        A = np.asarray(A, dtype=float)
        B = np.asarray(B, dtype=float)
        K, n, m = A.shape[0], A.shape[1], B.shape[2]
        self.K, self.n, self.m, self.p = K, n, m, int(p)
        self.n_r, self.n_x, self.n_dyn = self.p * m, K * n, K * n
        self.n_var = self.n_r + self.n_x
        if data.n != self.n_var or data.m < self.n_dyn or B.shape[:2] != (K, n):
            raise QPSetupError(f"StageKKT: the QP has {data.n} variables and {data.m} rows; the stages need "
                               f"{self.n_var} variables and {self.n_dyn} dynamics rows")
        self._A, self._B = A, B.copy()
        self._B[self.p:] = 0.0
        self._general: KKTSolver | None = None
        self._last: tuple[bytes, Any] | None = None
        self.fast_solves = 0
        self.general_solves = 0
        Hs = sp.csr_matrix(data.H)
        As = sp.csr_matrix(data.A)
        self._H, self._Acsr = Hs, As
        self._kmax = 1.0 + max(float(abs(Hs).max()) if Hs.nnz else 0.0, float(abs(As).max()) if As.nnz else 0.0)
        self.usable = self._dynamics_ok(As[: self.n_dyn]) and self._stages_of_H(Hs)
        if self.usable:
            self._rows_of(As[self.n_dyn:])
            coo = sp.csr_matrix(As[: self.n_dyn, self.n_r:]).tocoo()          # Ex, unit lower triangular
            self._band = np.zeros((2 * n, self.n_x), order="F")
            self._band[coo.row - coo.col, coo.col] = coo.data
            self._stage_rows()

    # ---- the staged structure (valid when ``usable``) ----------------------------------
    @property
    def dynamics(self) -> tuple[np.ndarray, np.ndarray]:
        """(A (K, n, n), B (K, n, m)), B zero from stage p on."""
        return self._A, self._B

    @property
    def stage_blocks(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """H's stage blocks (Q (K+1, n, n) on x_t, R (K, m, m) on r_t, S (K, m, n) on r_t x x_t)."""
        return self._Q, self._R, self._S

    @property
    def row_stage(self) -> np.ndarray:
        """Stage of each inequality row (-1: not on one stage)."""
        return self._row_stage

    @property
    def row_terms(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Each inequality row's coefficients on x_{t+1} (rows, n), x_t (rows, n) and r_t (rows, m)."""
        return self._a_next, self._a_cur, self._a_r

    @property
    def stage_rows(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(idx (K, a): the inequality rows of each stage, -1 padding; G (K, a, n), F (K, a, m): their
        coefficients on (x_t, r_t) through the dynamics)."""
        return self._idx, self._G, self._F

    @property
    def band(self) -> np.ndarray:
        """The dynamics' state block Ex (unit lower triangular) in LAPACK band storage."""
        return self._band

    # ---- set-up -------------------------------------------------------------------
    def _dynamics_ok(self, Ad: sp.csr_matrix) -> bool:
        """The first K*n rows are x_{t+1} - A_t x_t - B_t r_t: same pattern width and the same values on
        two test vectors (a different row would differ on them)."""
        K, n, m, p = self.K, self.n, self.m, self.p
        if Ad.nnz > K * n * (2 * n + m):
            return False
        rng = np.random.default_rng(12345)
        for _ in range(2):
            v = rng.standard_normal(self.n_var)
            r = np.zeros((K, m))
            r[:p] = v[: self.n_r].reshape(p, m)
            x = np.zeros((K + 1, n))
            x[1:] = v[self.n_r:].reshape(K, n)
            want = x[1:] - np.einsum("tab,tb->ta", self._A, x[:K]) - np.einsum("tab,tb->ta", self._B, r)
            got = (Ad @ v).reshape(K, n)
            scale = 1.0 + float(np.max(np.abs(want)))
            if float(np.max(np.abs(got - want))) > 1e-13 * scale:
                return False
        return True

    def _stage_of_var(self, cols: np.ndarray) -> np.ndarray:
        """Stage of each variable: r_t -> t, x_s -> s."""
        return np.where(cols < self.n_r, cols // self.m, (cols - self.n_r) // self.n + 1)

    def _stages_of_H(self, Hs: sp.csr_matrix) -> bool:
        coo = Hs.tocoo()
        st_r, st_c = self._stage_of_var(coo.row), self._stage_of_var(coo.col)
        if np.any(st_r != st_c):
            return False
        K, n, m, p, n_r = self.K, self.n, self.m, self.p, self.n_r
        self._Q = np.zeros((K + 1, n, n))
        self._R = np.zeros((K, m, m))
        self._S = np.zeros((K, m, n))                            # r_t x x_t
        rr, cc, vv = coo.row, coo.col, coo.data
        xx = (rr >= n_r) & (cc >= n_r)
        self._Q[st_r[xx], (rr[xx] - n_r) % n, (cc[xx] - n_r) % n] = vv[xx]
        ru = (rr < n_r) & (cc < n_r)
        self._R[st_r[ru], rr[ru] % m, cc[ru] % m] = vv[ru]
        rx = (rr < n_r) & (cc >= n_r)
        self._S[st_r[rx], rr[rx] % m, (cc[rx] - n_r) % n] = vv[rx]
        return bool(p <= K)

    def _rows_of(self, Ai: sp.csr_matrix) -> None:
        """Per inequality row: its stage t and coefficients on x_{t+1}, x_t and r_t (or invalid)."""
        n, m, n_r = self.n, self.m, self.n_r
        rows = Ai.shape[0]
        coo = Ai.tocoo()
        r, c, v = coo.row, coo.col, coo.data
        is_r = c < n_r
        s_x = np.where(is_r, -1, (c - n_r) // n + 1)
        smax = np.full(rows, -1)
        np.maximum.at(smax, r, s_x)
        t_r = np.where(is_r, c // m, -1)
        tr_max = np.full(rows, -1)
        np.maximum.at(tr_max, r, t_r)
        stage = np.where(smax >= 1, smax - 1, tr_max)
        ok = stage >= 0
        bad = np.zeros(rows, dtype=bool)
        np.logical_or.at(bad, r, np.where(is_r, t_r != stage[r], (s_x != smax[r]) & (s_x != smax[r] - 1)))
        ok &= ~bad
        self._row_stage = np.where(ok, stage, -1)
        self._a_next = np.zeros((rows, n))
        self._a_cur = np.zeros((rows, n))
        self._a_r = np.zeros((rows, m))
        nxt = ~is_r & (s_x == smax[r]) & ok[r]
        cur = ~is_r & (s_x == smax[r] - 1) & ok[r]
        rin = is_r & ok[r]
        self._a_next[r[nxt], (c[nxt] - n_r) % n] = v[nxt]
        self._a_cur[r[cur], (c[cur] - n_r) % n] = v[cur]
        self._a_r[r[rin], c[rin] % m] = v[rin]

    def _stage_rows(self) -> None:
        """Every inequality row on one stage written on (x_t, r_t) through the dynamics, padded per stage:
        G (K, a, n) = a_next A_t + a_cur, F (K, a, m) = a_next B_t + a_r; idx (K, a) the row (-1: padding)."""
        K, A, B = self.K, self._A, self._B
        stage = self._row_stage
        on = np.flatnonzero(stage >= 0)
        st = stage[on]
        order = np.argsort(st, kind="stable")
        counts = np.bincount(st, minlength=K)
        a = max(int(counts.max(initial=0)), 1)
        start = np.concatenate([[0], np.cumsum(counts)[:-1]])
        slot = np.arange(on.size) - np.repeat(start, counts)
        self._idx = np.full((K, a), -1, dtype=np.int64)
        self._idx[st[order], slot] = on[order]
        self._valid = self._idx >= 0
        self._safe = np.where(self._valid, self._idx, 0)
        vm = self._valid[:, :, None]
        an_p = np.where(vm, self._a_next[self._safe], 0.0)
        self._G = np.ascontiguousarray(an_p @ A + np.where(vm, self._a_cur[self._safe], 0.0))
        self._F = np.ascontiguousarray(an_p @ B + np.where(vm, self._a_r[self._safe], 0.0))

    # ---- the compiled recursion on weighted stage rows --------------------------------
    def factor(self, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Gains of min 1/2 v'(H + A_I' diag(d) A_I) v + f'v s.t. E v = 0 (A_I: the inequality rows, d (rows,)
        >= 0, zero on rows not on one stage): (Ku (p, m, n), Huu^-1 (p, m, m), A + B Ku (K, n, n)), by
        ``riccati.lq_factor``; LinAlgError if a stage's Huu is singular or not finite."""
        dp = np.where(self._valid, d[self._safe], 0.0)                          # (K, rows per stage)
        from .riccati import lq_factor  # (numba, imported where the staged backend runs: not with every QP)

        Ku, Hinv, Acl, ok = lq_factor(self._A, self._B, self._Q, self._R, self._S, self._G, self._F, dp, self.p)
        if not ok:
            raise np.linalg.LinAlgError("StageKKT: a stage's input Hessian is not finite")
        return Ku, Hinv, Acl

    def lq_solve(self, fac: tuple[np.ndarray, np.ndarray, np.ndarray], f: np.ndarray) -> np.ndarray:
        """v (n_var,) minimising the factored problem (:meth:`factor`) with linear term f (n_var,)."""
        K, n, m, p, n_r = self.K, self.n, self.m, self.p, self.n_r
        fx = np.zeros((K + 1, n))
        fx[1:] = f[n_r:].reshape(K, n)
        from .riccati import lq_solve

        r, x = lq_solve(self._A, self._B, *fac, np.ascontiguousarray(f[:n_r].reshape(p, m)), fx)
        return np.concatenate([r.reshape(-1), x[1:].reshape(-1)])

    def states_of(self, c: np.ndarray) -> np.ndarray:
        """v with r = 0 and E v = c (the dynamics' right-hand side, (K*n,)): one banded triangular solve."""
        x, info = lapack.dtbtrs(self._band, c.reshape(-1, 1), uplo="L", trans="N", diag="U")
        if info != 0:
            raise np.linalg.LinAlgError(f"StageKKT: dynamics solve failed (dtbtrs info {info})")
        return np.concatenate([np.zeros(self.n_r), x.reshape(-1)])

    def dynamics_multipliers(self, g_x: np.ndarray) -> np.ndarray:
        """nu (K*n,) with Ex' nu = g_x (the state stationarity rows' remainder): one banded triangular solve."""
        nu, info = lapack.dtbtrs(self._band, g_x.reshape(-1, 1), uplo="L", trans="T", diag="U")
        if info != 0:
            raise np.linalg.LinAlgError(f"StageKKT: adjoint solve failed (dtbtrs info {info})")
        return nu.reshape(-1)

    # ---- solves -------------------------------------------------------------------
    def solve(self, W: np.ndarray, rhs: np.ndarray) -> np.ndarray | None:
        """Solution of the KKT system of rows W (n_var + |W| unknowns), or None if it cannot be solved."""
        W = np.asarray(W)
        if self.usable:
            fac = self._factor(W)
            if fac is not None:
                sol = self._refined(W, rhs, lambda b: self._fast(fac, b))
                if sol is not None:
                    self.fast_solves += 1
                    return sol
        if not self.use_general:
            return None
        self.general_solves += 1
        return self._general_solve(W, rhs)

    def _apply(self, W: np.ndarray, s: np.ndarray) -> np.ndarray:
        """The KKT matrix of rows W times s."""
        nv = self.n_var
        v, y = s[:nv], s[nv:]
        AW = self._Acsr[W]
        return np.concatenate([self._H @ v + AW.T @ y, AW @ v])

    def _refined(self, W: np.ndarray, rhs: np.ndarray, solve: Any, steps: int = 2) -> np.ndarray | None:
        """Iterative refinement of ``solve`` against the exact KKT matrix: at most ``steps`` corrections,
        stopping once the residual is at rounding level; None unless the result solves the system."""
        sol = solve(rhs)
        if sol is None or not np.all(np.isfinite(sol)):
            return None
        tol = 1e-8 * (float(np.max(np.abs(rhs), initial=0.0)) + 1e-300) * self._kmax
        res = rhs - self._apply(W, sol)
        err = float(np.max(np.abs(res), initial=0.0))
        for _ in range(steps):
            if err <= 1e-6 * tol:
                break
            cand = sol + solve(res)
            res_c = rhs - self._apply(W, cand)
            err_c = float(np.max(np.abs(res_c), initial=0.0))
            if not err_c < err:
                break
            sol, res, err = cand, res_c, err_c
        if not np.all(np.isfinite(sol)) or err > tol:
            return None
        return sol

    def _factor(self, W: np.ndarray) -> dict[str, Any] | None:
        """The Riccati factorisation of working set W, or None outside the structure.

        Backwards over the stages. Stage t's rows R_t are its own active rows and the rows moved
        to it from stage t+1 (below), written in (x_t, r_t) as G x_t + F r_t = beta. With
        F = U S V' (SVD), the rows U_1' R_t whose F part has full rank r stay; the combinations
        U_2' R_t have no r_t part: they are rows on x_t alone, moved to stage t-1 (e.g. a torque
        at its limit reached at its rate limit fixes the torque one sample earlier). The rows
        kept (at most m, padded to m: a padded row reads mu = 0) and the inputs solve
        Kt [u; mu] = [-(Qux x + qu); beta - G x], Kt = [[Quu, F'], [F, D]], so u = Ku x + ku,
        mu = Kmu x + kmu with [Ku; Kmu] = -Kt^-1 [Qux; G]; the cost-to-go is
        P_t = Qxx - [Qux; G]' Kt^-1 [Qux; G] and, by the envelope theorem,
        p_t = f_x + Ku' f_r + Kmu' beta + (A + B Ku)' (p_{t+1} - P_{t+1} c_t).
        The rows' multipliers are mu_R = U [mu_kept; mu_moved] (U orthogonal).
        """
        key = W.tobytes()
        if self._last is not None and self._last[0] == key:
            return self._last[1]
        K, n, m, p, nd = self.K, self.n, self.m, self.p, self.n_dyn
        if W.size < nd or not np.array_equal(W[:nd], np.arange(nd)):
            return None
        Wi = W[nd:] - nd
        st = self._row_stage[Wi]
        if np.any(st < 0):
            return None
        order = np.argsort(st, kind="stable")
        bounds = np.searchsorted(st[order], np.arange(K + 1))
        an_all, ac_all, ar_all = self._a_next[Wi], self._a_cur[Wi], self._a_r[Wi]
        ma = 2 * m
        Kt = np.zeros((p, ma, ma))
        Kt[:, m:, m:] = np.eye(m)
        Rhs = np.zeros((p, ma, n + ma))
        Rhs[:, :, n:] = np.eye(ma)
        A, B, Q, R, S = self._A, self._B, self._Q, self._R, self._S
        Pn = np.zeros((K, n, n))                   # Pn[t] = P_{t+1}
        Pn[K - 1] = Q[K]
        X = np.zeros((p, ma, n + ma))              # [Ku; Kmu | Kt^-1] per stage
        AB = np.concatenate([A, B], axis=2)        # (K, n, n+m)
        dgesv = lapack.dgesv
        stages: list[tuple[Any, ...]] = []         # (t, own rows, U, rank, rows moved in, a_next of those)
        moved: np.ndarray | None = None            # rows on x_{t+1} moved to stage t
        for t in range(K - 1, -1, -1):
            own = order[bounds[t]:bounds[t + 1]]
            an = an_all[own]
            moved_in = moved
            if moved_in is not None:
                an = np.concatenate([an, moved_in])
            a = an.shape[0]
            r = 0
            if a:
                Gr = an @ A[t]
                Gr[: own.size] += ac_all[own]
                Fr = an @ B[t]
                Fr[: own.size] += ar_all[own]
                U, sv, _ = np.linalg.svd(Fr)
                r = int(np.count_nonzero(sv > RANK_RTOL * sv[0])) if sv.size and sv[0] > 0 else 0
                Ut = U.T
                if r < a:
                    if t == 0:                     # a row on x_0 (fixed): dependent or inconsistent rows
                        return None
                    moved = Ut[r:] @ Gr            # rows on x_t
                else:
                    moved = None
                stages.append((t, own, U, r, moved_in))
                if r:
                    Kt[t, m:m + r, :m] = Ut[:r] @ Fr
                    Kt[t, :m, m:m + r] = Kt[t, m:m + r, :m].T
                    Kt[t, m:m + r, m:m + r] = 0.0
                    Rhs[t, m:m + r, :n] = -(Ut[:r] @ Gr)
            else:
                moved = None
            P = Pn[t]
            if t >= p:
                if t >= 1:
                    Pn[t - 1] = Q[t] + A[t].T @ P @ A[t]
                continue
            M = AB[t].T @ (P @ AB[t])
            Kt[t, :m, :m] = R[t] + M[n:, n:]
            Rhs[t, :m, :n] = -(S[t] + M[n:, :n])
            _, _, x, info = dgesv(Kt[t], Rhs[t])
            if info != 0:
                return None
            X[t] = x
            if t >= 1:
                Pt = Q[t] + M[:n, :n] - Rhs[t, :, :n].T @ x[:, :n]
                Pt += Pt.T
                Pt *= 0.5
                Pn[t - 1] = Pt
        Ku = np.zeros((K, m, n))
        Kmu = np.zeros((K, m, n))
        Ku[:p], Kmu[:p] = X[:, :m, :n], X[:, m:, :n]
        Acl = A + np.einsum("tnm,tmk->tnk", B, Ku)
        fac = dict(Wi=Wi, stages=stages, Pn=Pn, Ku=Ku, Kmu=Kmu, Kinv=X[:, :, n:], Acl=Acl)
        self._last = (key, fac)
        return fac

    def _fast(self, fac: dict[str, Any], rhs: np.ndarray) -> np.ndarray:
        K, n, m, p, nd, n_r = self.K, self.n, self.m, self.p, self.n_dyn, self.n_r
        nv = self.n_var
        f, b = rhs[:nv], rhs[nv:]
        fr = np.zeros((K, m))
        fr[:p] = f[:n_r].reshape(p, m)
        fx = np.zeros((K + 1, n))                               # fx[s] on x_s
        fx[1:] = f[n_r:].reshape(K, n)
        c = b[:nd].reshape(K, n)
        Wi = fac["Wi"]
        bi = b[nd:]
        an_all = self._a_next[Wi]
        beta = np.zeros((K, m))
        carry = None                                            # right-hand sides of the moved rows
        for t, own, U, r, moved_in in fac["stages"]:            # t descending
            bR = bi[own] - an_all[own] @ c[t]
            if moved_in is not None:
                bR = np.concatenate([bR, carry - moved_in @ c[t]])
            y = U.T @ bR
            beta[t, :r] = y[:r]
            carry = y[r:] if r < y.size else None
        Pn, Ku, Kmu, Acl = fac["Pn"], fac["Ku"], fac["Kmu"], fac["Acl"]
        Pc = np.einsum("tab,tb->ta", Pn, c)                     # P_{t+1} c_t
        phi = fx[:K] + np.einsum("tmn,tm->tn", Ku, fr) + np.einsum("tmn,tm->tn", Kmu, beta) \
            - np.einsum("tab,ta->tb", Acl, Pc)
        pv = np.zeros((K + 1, n))                               # p_s
        pv[K] = fx[K]
        for t in range(K - 1, 0, -1):
            pv[t] = pv[t + 1] @ Acl[t] + phi[t]
        w = Pc - pv[1:]                                          # P_{t+1} c_t - p_{t+1}
        qu = -fr + np.einsum("tnm,tn->tm", self._B, w)
        kk = np.einsum("tab,tb->ta", fac["Kinv"], np.concatenate([-qu[:p], beta[:p]], axis=1))
        ku = np.zeros((K, m))
        kmu = np.zeros((K, m))
        ku[:p], kmu[:p] = kk[:, :m], kk[:, m:]
        d = np.einsum("tnm,tm->tn", self._B, ku) + c
        x = np.zeros((K + 1, n))
        for t in range(K):
            x[t + 1] = Acl[t] @ x[t] + d[t]
        u = np.einsum("tmn,tn->tm", Ku, x[:K]) + ku
        mu = np.einsum("tmn,tn->tm", Kmu, x[:K]) + kmu
        v = np.concatenate([u[:p].reshape(-1), x[1:].reshape(-1)])
        # the rows' multipliers: mu_R = U [mu_kept; multipliers of the rows moved to t-1], t ascending
        y_in = np.zeros(Wi.size)
        tail = np.zeros(0)
        for t, own, U, r, _ in reversed(fac["stages"]):
            nu = np.concatenate([mu[t, :r], tail]) if r < U.shape[0] else mu[t, :r]
            muR = U @ nu
            y_in[own] = muR[: own.size]
            tail = muR[own.size:]
        # dynamics multipliers from the state stationarity rows: Ex' y = f_x - (H v)_x - (A_W,ineq' mu)_x
        Ai = self._Acsr[nd + Wi]
        gx = f[n_r:] - (self._H @ v)[n_r:] - (Ai.T @ y_in)[n_r:]
        y_dyn, info = lapack.dtbtrs(self._band, gx.reshape(-1, 1), uplo="L", trans="T", diag="U")
        if info != 0:
            return np.full(rhs.shape, np.nan)
        return np.concatenate([v, y_dyn.reshape(-1), y_in])

    # ---- outside the structure ------------------------------------------------------
    def _general_solve(self, W: np.ndarray, rhs: np.ndarray) -> np.ndarray | None:
        AW = self._Acsr[W]
        Kmat = sp.bmat([[self._H, AW.T], [AW, None]], format="csc")
        if AW.shape[0] <= self.n_var:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                try:
                    lu = spla.splu(Kmat, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=1.0)
                except RuntimeError:
                    lu = None
            if lu is not None and np.all(lu.U.diagonal() != 0.0):
                sol = self._refined(W, rhs, lu.solve, steps=1)
                if sol is not None:
                    return sol
        return self.general.solve(W, rhs)

    @property
    def general(self) -> KKTSolver:
        """The general KKT solver (built when first needed)."""
        if self._general is None:
            self._general = KKTSolver(self.data)
        return self._general

    def __getattr__(self, name: str) -> Any:
        # anything else of the KKTSolver interface (e.g. a backend's own use of it) from the general solver
        if name.startswith("_"):
            raise AttributeError(name)
        return getattr(self.general, name)
