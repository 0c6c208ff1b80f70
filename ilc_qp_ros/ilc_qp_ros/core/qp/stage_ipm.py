"""The time-staged QP's backend: warm active set, else an interior point by Riccati recursion, then exact.

The multi-joint sparse QP (``core.sparse_ltv``; variables v = [r; x_1..x_K], the dynamics
x_{t+1} = A_t x_t + B_t r_t as equality rows, every inequality row on one stage) is solved
exactly by the primal-dual active-set iteration (``active_set``) with the Riccati KKT solves
of ``stage_kkt.StageKKT``. Warm-started from the previous trial's active set that takes one
or two KKT solves. A cold start on a trial whose torques ride their limits does not: the
block iteration oscillates among hundreds of rows with multipliers near zero (s = 1e-6),
and the general globalisation (``proximal``) factorises banded matrices of all 150,000
variables, or reduces degenerate sets by a dense NNLS (measured on 2 joints x p = 100 at
limits 0.9 of the first command's peak: 45 s, 43 s of it in NNLS; 6 x 5,000 did not finish).

So a cold start (no previous active set, or a warm start that does not converge within
``WARM_MAX_ITER`` KKT solves) runs a primal-dual interior-point method first: Mehrotra's
predictor-corrector on

    min 1/2 v'Hv + g'v   s.t.   E v = b (dynamics),   sigma_j a_i(j) v + s_j = beta_j,  s, lambda >= 0

(one side j per finite bound: sigma = +1, beta = u_i for an upper bound, sigma = -1,
beta = -l_i for a lower one). The dynamics hold at every iterate (the start solves them and
every direction keeps E dv = 0), so the dynamics multipliers never enter a direction: each
Newton system is the equality-constrained QP

    min 1/2 dv'(H + A_I' D A_I) dv + f'dv   s.t.  E dv = 0,   D = diag(sum_j lambda_j / s_j),

a linear-quadratic control problem once every row is written on its stage's (x_t, r_t)
through the dynamics (a_n x_{t+1} + a_c x_t + a_r r_t = (a_n A_t + a_c) x_t + (a_n B_t + a_r) r_t
on the feasible set): the row terms add G'DG, F'DG, F'DF to the stage costs, and one
backward Riccati recursion (``riccati.lq_factor``, compiled: O(K (n^3 + n^2 m)), the gains
kept) and one forward sweep (``riccati.lq_solve``) give
dv; the corrector reuses the gains, and each direction gets one step of iterative
refinement against the exact matrix (the barrier weights reach 1e16 near the end). About
15-25 iterations from any start, whatever the active set. The iteration runs until its
answer, with the dynamics multipliers from the state stationarity rows (one banded
triangular solve), passes the acceptance rule itself (``interface.KKTResidual.inaccuracy``:
componentwise, 1e-14), or its residual stops falling (then ``active_set.verify`` refines it).
The exact active-set solve of the rows it identified (the block iteration, at most
``POLISH_MAX_ITER`` KKT solves) replaces the answer when it converges: its residuals are at
rounding level. Only an answer that passes the acceptance rule is returned; if none does,
the general PDAS backend (globalised, Clarabel as its seed) is asked up to
``GENERAL_MAX_VARS`` variables, and above that the QP is refused (the ILC keeps its last
safe reference).

Why not the active set alone: on these QPs (s = 1e-6, every other sample deleted, torques
riding their limits) the working sets are ill-conditioned and nearly degenerate; the
recursion's solves of them can be inaccurate beyond refinement (then the warm start ends:
above ``GENERAL_MAX_VARS`` variables no sparse LU of all variables is tried, it costs 2.4 GB
and minutes at 6 joints x 5,000 samples).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import scipy.sparse as sp

from .active_set import PDAS_RTOL, _pdas, guess_active, verify
from .interface import ACCEPT_RTOL, REFUSED, QPData, QPProblem, QPResult, QPSetupError
from .pdas import PDASSolver
from .stage_kkt import StageKKT

__all__ = ["IPM_MAX_ITER", "IPM_STALL", "WARM_MAX_ITER", "StageIPM", "StagedQPSolver"]

#: Interior-point iterations before the cold start is given up (then the general PDAS backend).
IPM_MAX_ITER = 80

#: The interior point stops when its largest relative KKT residual (the acceptance rule's) has
#: not halved in this many iterations; then the exact active-set step takes its answer.
IPM_STALL = 4

#: ... counted once the residual is below this (far from the optimum it need not fall monotonically).
IPM_NEAR = 1e-8

#: KKT solves of the warm-started active-set iteration before the interior point takes over.
WARM_MAX_ITER = 6

#: Iterative-refinement steps of each interior-point direction against the exact Newton matrix.
REFINE_STEPS = 1

#: Up to this many variables a working set that the Riccati recursion does not solve accurately
#: (torques riding their limits over many samples at s = 1e-6: ill-conditioned) goes to a sparse LU.
GENERAL_MAX_VARS = 20_000

#: After an interior-point solve the next trial starts from the active rows whose multiplier is
#: at least this fraction of the largest.
WARM_Y_RTOL = 1e-6

#: KKT solves of the active-set step from the interior point's answer (else that answer is kept).
POLISH_MAX_ITER = 3

#: Fraction of the way to the boundary of s, lambda >= 0 an interior-point step goes.
_STEP_TO_BOUNDARY = 0.995


class StageIPM:
    """The interior-point method of the module docstring on the QP of one ``StageKKT``.

    Args:
        kkt: a usable StageKKT (``kkt.usable``) whose inequality rows all lie on one stage.

    ``iterate(problem)`` returns (x, y, iterations, converged); y holds the dynamics rows'
    multipliers and each inequality row's (OSQP's sign convention, ``interface``).
    """

    def __init__(self, kkt: StageKKT) -> None:
        if not kkt.usable or np.any(kkt.row_stage < 0):
            raise QPSetupError("StageIPM: the QP is not time-staged (StageKKT.usable, every row on one stage)")
        self.kkt = kkt
        K, n, m, p = kkt.K, kkt.n, kkt.m, kkt.p
        A, B = kkt.dynamics
        self._A, self._B = A, B
        Ai = sp.csr_matrix(kkt.data.A)[kkt.n_dyn:]
        self._Ai = Ai
        self._AiT = self._Ai.T.tocsr()
        self.n_ineq = Ai.shape[0]
        self.K, self.n, self.m, self.p = K, n, m, p

    # ---- the Newton systems: the compiled Riccati recursion of the stage rows (StageKKT) -------
    def _factor(self, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Gains of the LQ problem with the row weights d (n_ineq,) (``StageKKT.factor``)."""
        return self.kkt.factor(d)

    def _solve(self, fac: tuple[np.ndarray, np.ndarray, np.ndarray], f: np.ndarray) -> np.ndarray:
        """dv minimising 1/2 dv'(H + A_I'DA_I)dv + f'dv with E dv = 0, for the factor ``fac``."""
        return self.kkt.lq_solve(fac, f)

    def _states_of(self, b: np.ndarray) -> np.ndarray:
        """v with r = 0 and E v = b (the dynamics' right-hand side b, (K*n,)): one triangular solve."""
        return self.kkt.states_of(b)

    def dynamics_multipliers(self, grad: np.ndarray) -> np.ndarray:
        """nu with (E' nu)_x = -grad_x (the state stationarity rows): one banded triangular solve."""
        return self.kkt.dynamics_multipliers(-grad[self.kkt.n_r:])

    # ---- the iteration ---------------------------------------------------------------
    def iterate(self, problem: QPProblem, *, max_iter: int = IPM_MAX_ITER, rtol: float = ACCEPT_RTOL
                ) -> tuple[np.ndarray, np.ndarray, int, bool]:
        """Mehrotra's predictor-corrector from v solving the dynamics, slacks and multipliers of one scale,
        until (x, y) passes the acceptance rule at ``rtol`` (converged) or its largest relative KKT residual
        has not halved in ``IPM_STALL`` iterations (the rounding floor of the barrier's systems)."""
        d: QPData = problem.data
        nd = self.kkt.n_dyn
        g, l, u = problem.g, problem.l[nd:], problem.u[nd:]
        b = problem.u[:nd]
        if np.any(problem.l[:nd] != b) or np.any(l == u):
            raise QPSetupError("StageIPM: the dynamics rows must be equalities and the other rows inequalities")
        H, Ai, AiT = d.H, self._Ai, self._AiT
        fin_u, fin_l = np.isfinite(u), np.isfinite(l)
        row = np.concatenate([np.flatnonzero(fin_u), np.flatnonzero(fin_l)])       # the side's row
        sig = np.concatenate([np.ones(int(fin_u.sum())), -np.ones(int(fin_l.sum()))])
        beta = np.concatenate([u[fin_u], -l[fin_l]])
        ni = self.n_ineq
        v = self._states_of(b)
        av = Ai @ v
        # the start: slacks of at least a tenth of each row's size; multipliers of the size of the
        # gradient at the start or of the curvature times the start's largest violation (a projection
        # has g = 0), per unit of the row's norm
        a_row = np.maximum(np.asarray(d.a_row[nd:])[row], 1e-300)
        rsize = a_row + np.abs(beta)
        grad0 = np.asarray(H @ v).reshape(-1) + g
        slack0 = beta - sig * av[row]
        viol0 = float(np.max(-slack0 / a_row, initial=0.0))
        lscale = max(float(np.max(np.abs(grad0), initial=0.0)), float(np.max(d.h_row, initial=0.0)) * viol0, 1e-300)
        s = np.maximum(slack0, 0.1 * rsize)
        lam = lscale / a_row
        nsides = max(row.size, 1)
        converged = False
        it, best, since = 0, np.inf, 0
        y = np.zeros(d.m)
        best_xy: tuple[np.ndarray, np.ndarray] | None = None
        while it < max_iter:
            it += 1
            y_rows = np.bincount(row, weights=sig * lam, minlength=ni)
            grad = np.asarray(H @ v).reshape(-1) + g + AiT @ y_rows
            nu = self.dynamics_multipliers(grad)
            rp = sig * av[row] + s - beta
            mu = float(s @ lam) / nsides
            y = np.concatenate([nu, y_rows])
            rel = problem.residuals(v, y).relative
            if rel < best:
                best_xy = (v.copy(), y)
            if rel <= rtol:
                converged = True
                break
            if rel < 0.5 * best or best > IPM_NEAR:
                since = 0
            else:
                since += 1
                if since >= IPM_STALL:
                    break
            best = min(best, rel)
            dv_w = np.bincount(row, weights=lam / s, minlength=ni)
            fac = self._factor(dv_w)

            sides = (row, sig, s, lam, rp, grad, dv_w)

            def direction(rc: np.ndarray, sides: tuple[np.ndarray, ...] = sides, fac: Any = fac
                          ) -> tuple[np.ndarray, ...]:
                return self._direction(fac, sides, rc)

            _, _, ds_a, dl_a = direction(-s * lam)
            if not (np.all(np.isfinite(ds_a)) and np.all(np.isfinite(dl_a))):
                break
            a_aff = _max_step(s, ds_a, lam, dl_a)
            mu_aff = float((s + a_aff * ds_a) @ (lam + a_aff * dl_a)) / nsides
            centre = (mu_aff / mu) ** 3 if mu > 0 else 0.0
            dvv, adv, ds, dl = direction(centre * mu - s * lam - ds_a * dl_a)
            if not (np.all(np.isfinite(dvv)) and np.all(np.isfinite(ds)) and np.all(np.isfinite(dl))):
                break
            a = min(1.0, _STEP_TO_BOUNDARY * _max_step(s, ds, lam, dl))
            v = v + a * dvv
            av = av + a * adv
            s = s + a * ds
            lam = lam + a * dl
        if best_xy is not None and not converged:
            v, y = best_xy
        return v, y, it, converged

    def _direction(self, fac: Any, sides: tuple[np.ndarray, ...], rc: np.ndarray) -> tuple[np.ndarray, ...]:
        """(dv, A_I dv, ds, dlambda) of the Newton system with complementarity right-hand side rc."""
        row, sig, s, lam, rp, grad, dv_w = sides
        H, Ai, AiT = self.kkt.data.H, self._Ai, self._AiT
        w = np.bincount(row, weights=sig * (rc + lam * rp) / s, minlength=self.n_ineq)
        f = grad + AiT @ w
        dv = self._solve(fac, f)
        for _ in range(REFINE_STEPS):   # against the exact (H + A_I' D A_I): accurate when D is huge
            res = np.asarray(H @ dv).reshape(-1) + AiT @ (dv_w * (Ai @ dv)) + f
            dv = dv + self._solve(fac, res)
        adv = Ai @ dv
        ds = -rp - sig * adv[row]
        dl = (rc - lam * ds) / s
        return dv, adv, ds, dl


def _max_step(s: np.ndarray, ds: np.ndarray, lam: np.ndarray, dl: np.ndarray) -> float:
    """The largest a <= 1 with s + a ds >= 0 and lam + a dl >= 0."""
    a = 1.0
    for x, dx in ((s, ds), (lam, dl)):
        neg = dx < 0
        if neg.any():
            a = min(a, float(np.min(-x[neg] / dx[neg])))
    return a


class StagedQPSolver:
    """QPSolver of a time-staged QP (module docstring): warm active set, else interior point, then exact.

    Args:
        A, B: (K, n, n), (K, n, m) the dynamics; p: stages with an input (``StageKKT``).
        warm_max_iter: KKT solves of the warm-started iteration before the interior point.

    ``ipm_uses``, ``fallback_uses`` count the cold starts and the general backend's solves.
    """

    name = "pdas"

    def __init__(self, A: np.ndarray, B: np.ndarray, p: int, *, warm_max_iter: int = WARM_MAX_ITER,
                 residual_tol: float = ACCEPT_RTOL) -> None:
        self._dyn = (np.asarray(A, dtype=float), np.asarray(B, dtype=float), int(p))
        self.warm_max_iter = int(warm_max_iter)
        self.residual_tol = float(residual_tol)
        self._data: QPData | None = None
        self._kkt: StageKKT | None = None
        self._ipm: StageIPM | None = None
        self._fallback: PDASSolver | None = None
        self._up: np.ndarray | None = None
        self._lo: np.ndarray | None = None
        self.ipm_uses = 0
        self.fallback_uses = 0
        self.setup_time_s = 0.0

    def setup(self, H: Any, A: Any, l: np.ndarray, u: np.ndarray) -> None:
        t0 = time.perf_counter()
        data, lv, uv = QPData.checked(H, A, l, u)
        self._data, self._l, self._u = data, lv, uv
        Ad, Bd, p = self._dyn
        # above GENERAL_MAX_VARS variables the warm start's KKT solves stay on the Riccati path: a
        # working set it does not solve accurately ends the warm start (then the interior point), not
        # a sparse LU of every variable (6 joints x 5,000 samples: 2.4 GB and minutes per solve)
        self._kkt = StageKKT(data, Ad, Bd, p, general=data.n <= GENERAL_MAX_VARS)
        self._ipm = None
        if self._kkt.usable and not np.any(self._kkt.row_stage < 0):
            self._ipm = StageIPM(self._kkt)
        self._fallback = None
        self._up = self._lo = None
        self.setup_time_s = time.perf_counter() - t0

    def solve(self, g: np.ndarray, l: np.ndarray | None = None, u: np.ndarray | None = None) -> QPResult:
        if self._data is None or self._kkt is None:
            raise QPSetupError("StagedQPSolver.solve called before setup")
        problem = self._data.trial(g, l, u, self._l, self._u)
        if isinstance(problem, QPResult):
            return problem
        self._l, self._u = problem.l, problem.u
        t0 = time.perf_counter()
        kkt: Any = self._kkt        # a KKTSolver-like object (active_set's functions take it as one)
        iters = 0
        how = ""
        if self._up is not None and self._lo is not None:
            out = _pdas(kkt, problem, self._up, self._lo, max_iter=self.warm_max_iter, rtol=PDAS_RTOL,
                        accept_rtol=self.residual_tol, globalise=False)
            iters += out.iterations
            if out.converged:
                return self._result(problem, out.x, out.y, iters, t0, f"{out.iterations} active-set iterations (warm)",
                                    (out.up, out.lo))
            how = f"warm start: {out.reason}; "
        nd = kkt.n_dyn
        if self._ipm is not None and not np.any(problem.l[nd:] == problem.u[nd:]) \
                and np.array_equal(problem.l[:nd], problem.u[:nd]):
            self.ipm_uses += 1
            try:
                x, y, k, conv = self._ipm.iterate(problem)
            except np.linalg.LinAlgError as exc:
                x, y, k, conv = None, None, 0, False
                how += f"interior point: {exc}; "
            iters += k
            if x is not None and y is not None:
                ver = verify(problem, x, y, kkt=kkt, rtol=self.residual_tol, primal=False)
                iters += ver.iterations
                if ver.ok and ver.x is not None and ver.y is not None:
                    # the next trial's warm start: the rows the multipliers clearly hold (weakly active rows,
                    # y ~ 0 at their bound, make dependent working sets: a limit and a step bound at one sample)
                    up, lo = guess_active(problem, ver.x, ver.y)
                    strong = np.abs(ver.y) >= WARM_Y_RTOL * float(np.max(np.abs(ver.y[nd:]), initial=0.0))
                    strong[:nd] = True
                    up, lo = up & strong, lo & strong
                    how += f"interior point ({k} iterations{'' if conv else ', unconverged'}), "
                    # the exact answer of that active set when a few KKT solves find it (a direct solve:
                    # its residuals are at rounding level, the interior point's at the acceptance rule's)
                    out = _pdas(kkt, problem, up, lo, max_iter=POLISH_MAX_ITER, rtol=PDAS_RTOL,
                                accept_rtol=self.residual_tol, globalise=False)
                    iters += out.iterations
                    if out.converged:
                        return self._result(problem, out.x, out.y, iters, t0,
                                            f"{how}exact active set ({out.iterations} KKT solves)", (out.up, out.lo))
                    return self._result(problem, ver.x, ver.y, iters, t0,
                                        f"{how}accepted (its active set: {out.reason})", (up, lo))
                how += f"interior point ({k} iterations): {ver.reason}; "
        if self._data.n > GENERAL_MAX_VARS:
            # no general backend at this size (its banded and sparse LUs of every variable cost gigabytes
            # and minutes per solve): refused, the ILC keeps its last safe reference
            return QPResult(None, None, REFUSED, False, iterations=iters, solve_time_s=time.perf_counter() - t0,
                            message=f"{how}no exact answer (the general PDAS backend is not used above "
                                    f"{GENERAL_MAX_VARS} variables)", problem=problem)
        self.fallback_uses += 1
        if self._fallback is None:
            self._fallback = PDASSolver(kkt_factory=lambda data: StageKKT(data, *self._dyn))
            self._fallback.setup(self._data.H, self._data.A, self._l, self._u)
        res = self._fallback.solve(problem.g, problem.l, problem.u)
        res.message = f"{how}general PDAS: {res.message}"
        res.iterations += iters
        res.solve_time_s = time.perf_counter() - t0
        if res.ok and res.x is not None and res.y is not None:
            self._up, self._lo = guess_active(problem, res.x, res.y)
        return res

    def _result(self, problem: QPProblem, x: Any, y: Any, iters: int, t0: float, message: str,
                active: tuple[np.ndarray, np.ndarray] | None = None) -> QPResult:
        up, lo = guess_active(problem, x, y) if active is None else active
        self._up, self._lo = up, lo
        n_active = int(np.count_nonzero((up | lo) & ~(problem.l == problem.u)))
        return QPResult(x, y, "solved", True, iterations=iters, solve_time_s=time.perf_counter() - t0,
                        message=message, info={"active": n_active, "refined": True, "ipm_uses": self.ipm_uses},
                        problem=problem)

