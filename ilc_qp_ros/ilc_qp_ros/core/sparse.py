"""The non-condensed (sparse) quadratic-cost ILC QP for long trials (Sections III-V).

The condensed QP of Eqs. (16)-(17) / (28)-(29) has the step delta r as its only variable;
its Hessian H = sI + P_D'P_D and the constraint rows Pz (Eqs. 27, 31, 40) are dense
p x p matrices: O(p^2) memory and O(p^3) set-up. Here the trajectory of the closed loop is
kept as variables instead, and the loop's difference equation links them:

    variables   v = [dr (p*m); dx(1), ..., dx(K) (K*n)]       (trial-to-trial changes)
    dynamics    dx(t+1) = A dx(t) + B dr(t),  t = 0..K-1,     dx(0) = G dr(0)
                (dr(t) = 0 for t >= p; G = ClosedLoop.r0_to_x0, usually 0)
    outputs     dy(row k) = C_y dx(k+d) + D_y dr(k+d)          (the rows of P, Eq. 5/24)
                dz(row k) = C_z dx(k+o) + D_z dr(k+o)          (the rows of Pz, per signal offset o)
    minimise    1/2 (e_D - dy_D)' Q (e_D - dy_D) + 1/2 dr' R dr        (Eqs. 14, 28)
    subject to  the dynamics (banded equality rows), and, as rows of sparse matrices,
                lower - z_j <= dz <= upper - z_j                        (Eqs. 17, 29)
                dt*rate_lower <= D (z_j + dz) - [z(0); 0] <= dt*rate_upper  (optional)
                |dr| <= step_bound                                       (optional, Sec. VII)

Eliminating dx gives back exactly the condensed QP (dy = P dr, dz = Pz dr), so the step is
the same; so are the multipliers of the limit, rate and step rows. Every matrix here is
scipy.sparse with O(p) nonzeros (no dense p x p array is ever formed); set-up is O(p); one
interior-point iteration (Clarabel) or ADMM iteration (OSQP) is O(p) on the banded KKT
system. H and the constraint matrix are built once per design; per trial only the linear
term g = -S_D' Q e_D and the bounds change.

Shapes follow lifting.LiftedModel: vectors are time-major (row k*ny + i is output i at
sample k + d; row k*nz + i is constrained signal i at sample k + o_i).

Main objects:

* :class:`SparseTrialModel` -- the lifted model without P: ``response`` (= P dr, Pz dr by
  one banded solve), ``adjoint`` (= P' w, Pz' w), ``free_response``;
* :class:`SparseQuadraticCostQP` -- the QP above, set up once, ``update(error, z)`` per
  trial, returning a :class:`SparseStep` with the step, the predicted z, the solver result,
  independently recomputed limit violations and the condensed KKT residual (matrix-free).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .deletion import Deletion
from .laws import ConstraintSet, _check_vector
from .qp import QPResult, QPSolver, make_solver

__all__ = [
    "SparseFormulationError",
    "SparseTrialModel",
    "SparseQuadraticCostQP",
    "SparseStep",
    "DEFAULT_VIOLATION_RTOL",
]

DEFAULT_VIOLATION_RTOL = 1e-9
DEFAULT_SHRINK_MAX = 1e-6


class SparseFormulationError(ValueError):
    """Bad input to the sparse formulation (shapes, weights, limits, loop)."""


# --------------------------------------------------------------------------- model
class SparseTrialModel:
    """A closed loop over one trial of p reference samples, kept as banded sparse matrices.

    The counterpart of ``lifting.lift(cl, p)`` without the dense Toeplitz matrices:
    ``response(dr)`` returns (P dr, Pz dr) and ``adjoint(wy, wz)`` returns P' wy + Pz' wz,
    both in O(p) by one banded triangular solve (SuperLU of the block-bidiagonal dynamics
    matrix, factorised once).

    Args:
        loop: a ``models.ClosedLoop`` (inputs [r; disturbances], outputs [y; z]).
        p: reference samples per trial (>= 1).
        relative_degree: the y offset d (default: detected as ``lifting.lift`` does).

    Attributes:
        p, m, ny, nz, n (closed-loop states), K (state samples kept as variables),
        y_offset (d), z_offsets, z_names, dt.
        n_r = p*m, n_x = K*n, n_var = n_r + n_x.
        E_dyn: (K*n, n_var) the dynamics rows [-Er, Ex] (E_dyn v = 0).
        S_y: (p*ny, n_var) and S_z: (p*nz, n_var) output rows (dy = S_y v, dz = S_z v).
    """

    def __init__(self, loop: Any, p: int, *, relative_degree: int | None = None) -> None:
        from .lifting import _relative_degree_of
        from .models import ClosedLoop

        if not isinstance(loop, ClosedLoop):
            raise SparseFormulationError(f"SparseTrialModel: expected a ClosedLoop, got {type(loop).__name__}")
        if isinstance(p, bool) or int(p) != p or p < 1:
            raise SparseFormulationError(f"SparseTrialModel: p must be a positive integer, got {p!r}")
        p = int(p)
        s = loop.system
        n, m, ny, nz = s.n_states, loop.m, loop.ny, loop.nz
        A, B = s.A, s.B[:, :m]
        C, D = s.C, s.D[:, :m]
        d = _relative_degree_of(loop.y_system) if relative_degree is None else int(relative_degree)
        if d < 0:
            raise SparseFormulationError(f"relative_degree must be >= 0, got {relative_degree}")
        if d > 0 and np.any(D[:ny] != 0.0):
            raise SparseFormulationError(f"relative_degree={d} but y has direct feedthrough from r (D_y != 0)")
        offs = tuple(loop.z_offsets)
        self.loop = loop
        self.p, self.m, self.ny, self.nz, self.n = p, m, ny, nz, n
        self.y_offset, self.z_offsets, self.z_names = d, offs, tuple(loop.z_names)
        self.dt = loop.dt
        K = max((p - 1 + d,) + tuple(p - 1 + o for o in offs))
        self.K = K
        self.n_r, self.n_x = p * m, K * n
        self.n_var = self.n_r + self.n_x
        G = loop.r0_to_x0
        self._G = None if G is None or not np.any(G) else np.asarray(G, dtype=float)

        # dynamics: x(t) - A x(t-1) - B r(t-1) = 0 for t = 1..K; x(0) = G r(0)
        Ex = (sp.identity(K * n, format="csr") - sp.kron(sp.eye(K, k=-1), A, format="csr")) if K else sp.csr_matrix((0, 0))
        Er = sp.kron(sp.eye(K, p), B, format="csr") if K else sp.csr_matrix((0, p * m))
        if self._G is not None and K:
            Er = Er + sp.kron(_unit(K, p, 0, 0), A @ self._G, format="csr")
        self.Ex = Ex.tocsc()
        self.Er = Er.tocsr()
        self.E_dyn = sp.hstack([-self.Er, self.Ex], format="csr")
        self._lu = spla.splu(self.Ex, permc_spec="NATURAL", diag_pivot_thresh=0.0) if K else None

        self.S_y = self._output_rows(C[:ny], D[:ny], d)
        if nz:
            per = [self._output_rows(C[ny + i:ny + i + 1], D[ny + i:ny + i + 1], offs[i]) for i in range(nz)]
            stacked = sp.vstack(per, format="csr")            # channel-major rows i*p + k
            perm = (np.arange(p)[:, None] + p * np.arange(nz)[None, :]).reshape(-1)
            self.S_z = stacked[perm]                           # time-major rows k*nz + i
        else:
            self.S_z = sp.csr_matrix((0, self.n_var))
        self._Syr, self._Syx = self.S_y[:, :self.n_r].tocsr(), self.S_y[:, self.n_r:].tocsr()
        self._Szr, self._Szx = self.S_z[:, :self.n_r].tocsr(), self.S_z[:, self.n_r:].tocsr()

    def _output_rows(self, Co: np.ndarray, Do: np.ndarray, o: int) -> sp.csr_matrix:
        """Rows k = 0..p-1 of C_o x(k+o) + D_o r(k+o) as a (p*q, n_var) sparse matrix."""
        p, K, m = self.p, self.K, self.m
        Sr = sp.kron(sp.eye(p, p, k=o), Do, format="csr") if np.any(Do) else sp.csr_matrix((p * Co.shape[0], p * m))
        if o == 0 and self._G is not None:
            Sr = Sr + sp.kron(_unit(p, p, 0, 0), Co @ self._G, format="csr")
        Sx = sp.kron(sp.eye(p, K, k=o - 1), Co, format="csr") if K else sp.csr_matrix((p * Co.shape[0], 0))
        return sp.hstack([Sr, Sx], format="csr")

    # ---- maps ------------------------------------------------------------------------
    def states(self, dr: np.ndarray) -> np.ndarray:
        """dx(1..K) stacked (K*n,) for a reference change dr (p*m,): one banded solve."""
        dr = self._vec(dr, self.n_r, "dr")
        if self._lu is None:
            return np.zeros(0)
        return self._lu.solve(self.Er @ dr)

    def response(self, dr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(P dr (p*ny,), Pz dr (p*nz,)), the changes of y and z (Eqs. 6, 27/31/40), O(p)."""
        dr = self._vec(dr, self.n_r, "dr")
        X = self.states(dr)
        return self._Syr @ dr + self._Syx @ X, self._Szr @ dr + self._Szx @ X

    def adjoint(self, wy: np.ndarray | None = None, wz: np.ndarray | None = None) -> np.ndarray:
        """P' wy + Pz' wz, (p*m,), by the transposed banded solve (adjoint recursion), O(p)."""
        out = np.zeros(self.n_r)
        ux = np.zeros(self.n_x)
        if wy is not None:
            wy = self._vec(wy, self.p * self.ny, "wy")
            out += self._Syr.T @ wy
            ux += self._Syx.T @ wy
        if wz is not None:
            wz = self._vec(wz, self.p * self.nz, "wz")
            out += self._Szr.T @ wz
            ux += self._Szx.T @ wz
        if self._lu is not None and np.any(ux):
            out += self.Er.T @ self._lu.solve(ux, trans="T")
        return out

    def free_response(self, x0: np.ndarray | None = None, disturbance: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(y_free (p*ny,), z_free (p*nz,)): the outputs with r = 0 (Eq. 24/36), by simulation."""
        s = self.loop.system
        nd = self.loop.n_disturbances
        N = self.K + 1
        w = np.zeros((N, self.m + nd))
        if disturbance is not None:
            v = np.asarray(disturbance, dtype=float)
            if v.ndim == 1 and nd == 1:
                v = v.reshape(-1, 1)
            if nd == 0 or v.ndim != 2 or v.shape[1] != nd or v.shape[0] < N:
                raise SparseFormulationError(f"disturbance has shape {v.shape}, expected (N >= {N}, {nd})")
            w[:, self.m:] = v[:N]
        yall, _ = s.simulate(w, None if x0 is None else np.asarray(x0, dtype=float))
        d, ny = self.y_offset, self.ny
        y_free = yall[d:d + self.p, :ny].reshape(-1)
        z_free = np.zeros((self.p, self.nz))
        for i, o in enumerate(self.z_offsets):
            z_free[:, i] = yall[o:o + self.p, ny + i]
        return y_free, z_free.reshape(-1)

    def _vec(self, v: Any, n: int, name: str) -> np.ndarray:
        a = np.asarray(v, dtype=float).reshape(-1)
        if a.shape != (n,):
            raise SparseFormulationError(f"{name} has shape {np.shape(v)}, expected ({n},)")
        return a

    @property
    def nnz(self) -> int:
        """Nonzeros of the structure matrices (dynamics and output rows)."""
        return int(self.E_dyn.nnz + self.S_y.nnz + self.S_z.nnz)


def _make_solver(solver: str | QPSolver, options: dict[str, Any]) -> QPSolver:
    """``qp.make_solver``, also knowing the backends of ``qp_backends`` by name."""
    from .qp import SOLVERS

    if isinstance(solver, str) and solver not in SOLVERS:
        from . import qp_backends

        local = {"daqp": qp_backends.DAQPSolver, "clarabel": qp_backends.ClarabelSolver,
                 "pdas": qp_backends.PDASSolver, "auto": qp_backends.AutoSolver}
        if solver in local:
            return local[solver](**options)
    return make_solver(solver, **options)


def _unit(rows: int, cols: int, i: int, j: int) -> sp.csr_matrix:
    return sp.csr_matrix(([1.0], ([i], [j])), shape=(rows, cols))


# --------------------------------------------------------------------------- weights / limits
def _diag_weight(W: Any, n_full: int, n: int, mask: np.ndarray | None, name: str) -> sp.csr_matrix:
    """A symmetric PSD weight as a sparse (n, n) matrix: scalar, (n,) / (n_full,) diagonal, or sparse."""
    if sp.issparse(W):
        M = sp.csr_matrix(W, dtype=float)
        if mask is not None and M.shape == (n_full, n_full) and n_full != n:
            M = M[mask][:, mask]
        if M.shape != (n, n):
            raise SparseFormulationError(f"{name} has shape {M.shape}, expected ({n}, {n})")
        if M.nnz and abs(M - M.T).max() > 1e-12 * abs(M).max():
            raise SparseFormulationError(f"{name} must be symmetric")
        return M
    arr = np.asarray(W, dtype=float)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.ndim == 2:
        raise SparseFormulationError(f"{name}: give a scalar, a diagonal vector or a scipy.sparse matrix "
                                     "(a dense matrix would defeat the sparse formulation)")
    if mask is not None and arr.shape == (n_full,) and n_full != n:
        arr = arr[mask]
    if arr.shape != (n,):
        raise SparseFormulationError(f"{name} diagonal has shape {arr.shape}, expected ({n},)")
    if not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise SparseFormulationError(f"{name} must be finite and >= 0")
    return sp.diags(arr, format="csr")


def _limit_vec(v: Any, name: str, p: int, nz: int) -> np.ndarray:
    a = np.atleast_1d(np.asarray(v, dtype=float))
    if a.ndim != 1 or np.isnan(a).any():
        raise SparseFormulationError(f"limits.{name} must be a 1-D array without NaN")
    if a.shape == (nz,):
        return np.tile(a, p)
    if a.shape == (p * nz,):
        return a.copy()
    raise SparseFormulationError(f"limits.{name} has shape {a.shape}; the model needs ({nz},) or ({p * nz},)")


def _mag(lo: np.ndarray, up: np.ndarray) -> np.ndarray:
    m = np.maximum(np.where(np.isfinite(lo), np.abs(lo), 0.0), np.where(np.isfinite(up), np.abs(up), 0.0))
    return np.where(m > 0, m, 1.0)


# --------------------------------------------------------------------------- result
@dataclass
class SparseStep:
    """One trial's update from the sparse formulation.

    Attributes:
        ok: the step is safe to apply (solver optimum, every limit met to ``violation_rtol``
            of its magnitude, checked by an independent forward solve of the dynamics).
        status: "ok", "ok_shrunk" (scaled by alpha < 1 to remove a tiny violation),
            "infeasible", "solver_failed" or "limit_violation" (the values of laws.UpdateStatus).
        step: delta r, (p*m,), or None.
        z_predicted: z_j + Pz step, (p*nz,), or None.
        iterations, solve_time_s: the solver's; total_time_s: the whole update (g, l, u,
            solve, checks).
        max_violation: largest limit violation of the (returned) step relative to the limit's
            magnitude (0 when every row holds).
        alpha: safety-net scaling (1.0 = none).
        kkt_sparse: KKT residual (qp.KKTResidual) of the sparse QP at the solver's (x, y).
        condensed_stationarity: ||R dr + P_D'Q(P_D dr - e_D) + rows' y||_inf, the condensed
            problem's stationarity with the multipliers of the inequality rows, computed
            matrix-free (adjoint solve); relative to ``condensed_scale``.
        qp: the raw QPResult.
    """

    ok: bool
    status: str
    step: np.ndarray | None
    z_predicted: np.ndarray | None
    iterations: int = 0
    solve_time_s: float = 0.0
    total_time_s: float = 0.0
    max_violation: float = float("nan")
    alpha: float = 1.0
    message: str = ""
    kkt_sparse: Any = None
    condensed_stationarity: float = float("nan")
    condensed_scale: float = float("nan")
    qp: QPResult | None = field(default=None, repr=False)


# --------------------------------------------------------------------------- the QP
class SparseQuadraticCostQP:
    """Quadratic-cost ILC with limits (Eqs. 14-17, 28-29) in the non-condensed form.

    Set up once per design (the loop, p, weights, deletion, limits); ``update`` once per
    trial. The step equals ``laws.QuadraticCostILC``'s (tests/test_sparse.py).

    Args:
        model: a SparseTrialModel, or a ClosedLoop together with ``p``.
        p: trial length when ``model`` is a ClosedLoop.
        s: gain of Eq. (14) (R = sI, Q = I). Give either s or R.
        Q: weight of the kept errors: scalar, diagonal ((n_kept,) or (p*ny,) before deletion)
            or scipy.sparse. Default 1.
        R: weight of the step: scalar, (p*m,) diagonal or scipy.sparse.
        deletion: Deletion, "every_other", "none" or None (= none), Section II.D.
        limits: an object with ``lower``, ``upper`` ((nz,) or (p*nz,)), ``rate_lower``,
            ``rate_upper`` (per second, or None) and ``step_bound`` (or None), e.g.
            ``laws.Limits``; None for no limits (then only the dynamics rows remain).
        dt: sample time, s (rate limits; default the loop's).
        z_initial: z(0), (nz,), for the first rate row (default 0).
        solver: "pdas" (default: exact warm-started active-set iteration on the sparse KKT
            system, seeded by Clarabel when it fails; see qp_backends.PDASSolver), "clarabel"
            (interior point: feasible, but its step is only accurate to ~tol / s), "osqp", or a
            QPSolver instance. Options via ``solver_options``.
        violation_rtol, shrink_max_violation: the safety invariant of ``laws`` (a step
            breaking a limit by more than violation_rtol of its magnitude is scaled down by a
            ratio test if the excess is at most shrink_max_violation, else rejected).
    """

    def __init__(self, model: Any, p: int | None = None, *, s: float | None = None, Q: Any = None,
                 R: Any = None, deletion: Deletion | str | None = None, limits: Any = None,
                 dt: float | None = None, z_initial: np.ndarray | None = None,
                 solver: str | QPSolver = "pdas", solver_options: dict[str, Any] | None = None,
                 violation_rtol: float = DEFAULT_VIOLATION_RTOL,
                 shrink_max_violation: float = DEFAULT_SHRINK_MAX) -> None:
        t0 = time.perf_counter()
        if not isinstance(model, SparseTrialModel):
            if p is None:
                raise SparseFormulationError("give p together with a ClosedLoop")
            model = SparseTrialModel(model, p)
        elif p is not None and int(p) != model.p:
            raise SparseFormulationError(f"p={p} but the model has p={model.p}")
        self.model = mdl = model
        p, m, ny, nz = mdl.p, mdl.m, mdl.ny, mdl.nz
        self.p, self.m, self.ny, self.nz = p, m, ny, nz
        self.deletion = self._deletion(deletion)
        if (s is None) == (R is None):
            raise SparseFormulationError("give exactly one of s (R = sI) and R")
        nk = self.deletion.n_kept
        mask = self.deletion.row_mask
        self.Qw = _diag_weight(1.0 if Q is None else Q, p * ny, nk, mask, "Q")
        self.Rw = _diag_weight(s if s is not None else R, p * m, p * m, None, "R")
        if s is not None and (not np.isfinite(float(s)) or float(s) < 0):
            raise SparseFormulationError(f"s must be finite and >= 0, got {s}")
        if not (0 < violation_rtol < 1e-3):
            raise SparseFormulationError(f"violation_rtol must be in (0, 1e-3), got {violation_rtol}")
        self.violation_rtol = float(violation_rtol)
        self.shrink_max_violation = float(max(shrink_max_violation, violation_rtol))

        kept = self.deletion.kept_rows
        self.S_D = mdl.S_y[kept].tocsr()                      # dy_D = S_D v
        self._SDQ_T = (self.Qw @ self.S_D).T.tocsr()          # g = -(Q S_D)' e_D
        H = self.S_D.T @ self.Qw @ self.S_D
        Rpad = sp.block_diag([self.Rw, sp.csr_matrix((mdl.n_x, mdl.n_x))], format="csr")
        H = (H + Rpad).tocsc()
        self.H = ((H + H.T) * 0.5).tocsc()

        # inequality rows (the same functions of dr as laws.ConstraintSet's rows)
        blocks: dict[str, slice] = {}
        rows: list[sp.csr_matrix] = []
        lo_abs: list[np.ndarray] = []
        up_abs: list[np.ndarray] = []
        scales: list[np.ndarray] = []
        r0 = 0
        self.limits = limits
        self.dt = None
        self.z_initial = np.zeros(nz)
        self._has_rate = False
        if limits is not None:
            if nz == 0 and getattr(limits, "step_bound", None) is None:
                raise SparseFormulationError("limits given but the loop has no constrained signal (nz = 0)")
            if nz:
                lo = _limit_vec(limits.lower, "lower", p, nz)
                up = _limit_vec(limits.upper, "upper", p, nz)
                if np.any(lo > up):
                    raise SparseFormulationError("limits: lower > upper")
                rows.append(mdl.S_z)
                lo_abs.append(lo)
                up_abs.append(up)
                scales.append(_mag(lo, up))
                blocks["limit"] = slice(r0, r0 + p * nz)
                r0 += p * nz
                rl_in, ru_in = getattr(limits, "rate_lower", None), getattr(limits, "rate_upper", None)
                if rl_in is not None or ru_in is not None:
                    dtv = mdl.dt if dt is None else float(dt)
                    if dtv is None or not np.isfinite(dtv) or dtv <= 0:
                        raise SparseFormulationError("rate limits need the sample time dt > 0 (seconds)")
                    self.dt = dtv
                    if z_initial is not None:
                        zi = np.atleast_1d(np.asarray(z_initial, dtype=float))
                        if zi.shape != (nz,) or not np.all(np.isfinite(zi)):
                            raise SparseFormulationError(f"z_initial must be finite with shape ({nz},)")
                        self.z_initial = zi
                    rl = np.full(p * nz, -np.inf) if rl_in is None else _limit_vec(rl_in, "rate_lower", p, nz)
                    ru = np.full(p * nz, np.inf) if ru_in is None else _limit_vec(ru_in, "rate_upper", p, nz)
                    self._Dd = (sp.identity(p * nz, format="csr") - sp.eye(p * nz, k=-nz, format="csr")).tocsr()
                    rows.append((self._Dd @ mdl.S_z).tocsr())
                    lo_abs.append(rl * dtv)
                    up_abs.append(ru * dtv)
                    scales.append(_mag(rl * dtv, ru * dtv))
                    blocks["rate"] = slice(r0, r0 + p * nz)
                    r0 += p * nz
                    self._has_rate = True
            sb = getattr(limits, "step_bound", None)
            if sb is not None:
                sb = float(sb)
                if not np.isfinite(sb) or sb <= 0:
                    raise SparseFormulationError(f"step_bound must be positive and finite, got {sb}")
                rows.append(sp.hstack([sp.identity(p * m, format="csr"), sp.csr_matrix((p * m, mdl.n_x))],
                                      format="csr"))
                lo_abs.append(np.full(p * m, -sb))
                up_abs.append(np.full(p * m, sb))
                scales.append(np.full(p * m, sb))
                blocks["step"] = slice(r0, r0 + p * m)
                r0 += p * m
        self.blocks = blocks
        self.n_ineq = r0
        self.A_ineq = sp.vstack(rows, format="csr") if rows else sp.csr_matrix((0, mdl.n_var))
        self._lo_abs = np.concatenate(lo_abs) if lo_abs else np.zeros(0)
        self._up_abs = np.concatenate(up_abs) if up_abs else np.zeros(0)
        self.scale = np.concatenate(scales) if scales else np.zeros(0)
        self.n_eq = mdl.E_dyn.shape[0]
        self.A = sp.vstack([mdl.E_dyn, self.A_ineq], format="csc")

        self.solver = _make_solver(solver, solver_options or {})
        l0, u0 = self.bounds(np.zeros(p * nz))
        ts = time.perf_counter()
        self.solver.setup(self.H, self.A, l0, u0)
        self.solver_setup_time_s = time.perf_counter() - ts
        self.setup_time_s = time.perf_counter() - t0

    def _deletion(self, deletion: Deletion | str | None) -> Deletion:
        p, ny = self.p, self.ny
        if deletion is None or deletion == "none":
            return Deletion.none(p, ny)
        if deletion == "every_other":
            return Deletion.every_other(p, ny)
        if isinstance(deletion, Deletion):
            if (deletion.p, deletion.ny) != (p, ny):
                raise SparseFormulationError(f"deletion is for p={deletion.p}, ny={deletion.ny}; "
                                             f"the model has p={p}, ny={ny}")
            return deletion
        raise SparseFormulationError(f"deletion must be a Deletion, 'every_other', 'none' or None, got {deletion!r}")

    # ---- per-trial data --------------------------------------------------------------
    def linear_term(self, error: np.ndarray) -> np.ndarray:
        """g = -S_D' Q e_D, (n_var,) (the condensed g = -P_D' Q e_D after elimination)."""
        e = self._check(error, self.p * self.ny, "error")
        return -(self._SDQ_T @ self.deletion.apply(e))

    def row_offsets(self, z_base: np.ndarray) -> np.ndarray:
        """Values of the inequality rows at dr = 0: (z_base; D z_base - [z(0); 0]; 0)."""
        parts = []
        if "limit" in self.blocks:
            parts.append(z_base)
        if self._has_rate:
            r = self._Dd @ z_base
            r[: self.nz] -= self.z_initial
            parts.append(r)
        if "step" in self.blocks:
            parts.append(np.zeros(self.p * self.m))
        return np.concatenate(parts) if parts else np.zeros(0)

    def bounds(self, z_base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(l, u) of all rows (dynamics rows = 0, then the inequality rows) for z_j = z_base."""
        off = self.row_offsets(z_base)
        zeros = np.zeros(self.n_eq)
        return (np.concatenate([zeros, self._lo_abs - off]), np.concatenate([zeros, self._up_abs - off]))

    def ineq_values(self, dr: np.ndarray) -> np.ndarray:
        """The inequality rows (dz; D dz; dr) for a step dr, by an independent forward solve."""
        _, dz = self.model.response(dr)
        parts = []
        if "limit" in self.blocks:
            parts.append(dz)
        if self._has_rate:
            parts.append(self._Dd @ dz)
        if "step" in self.blocks:
            parts.append(dr)
        return np.concatenate(parts) if parts else np.zeros(0)

    # ---- the update ------------------------------------------------------------------
    def update(self, error: np.ndarray, z_measured: np.ndarray | None = None) -> SparseStep:
        """One trial: g, l, u; solve; check the limits on an independent forward solve.

        Args:
            error: e_j = y* - y_j, (p*ny,).
            z_measured: z_j, (p*nz,) (required when there are limits on z).
        """
        t0 = time.perf_counter()
        p, nz = self.p, self.nz
        e = self._check(error, p * self.ny, "error")
        if z_measured is None:
            if "limit" in self.blocks:
                raise SparseFormulationError("z_measured (p*nz,) is required when limits are set")
            z = np.zeros(p * nz)
        else:
            z = self._check(z_measured, p * nz, "z_measured")
        g = self.linear_term(e)
        l, u = self.bounds(z)
        res = self.solver.solve(g, l, u)
        if not res.ok or res.x is None:
            status = "infeasible" if ("infeasible" in res.status or res.status == "invalid bounds") else "solver_failed"
            return SparseStep(False, status, None, None, iterations=res.iterations, solve_time_s=res.solve_time_s,
                              total_time_s=time.perf_counter() - t0, message=f"QP not solved: {res.status} ({res.message})",
                              qp=res)
        dr = np.array(res.x[: self.model.n_r])
        li, ui = l[self.n_eq:], u[self.n_eq:]
        vals = self.ineq_values(dr)
        viol = self._violation(vals, li, ui)
        alpha, status, msg = 1.0, "ok", f"QP {res.status}: {res.message}"
        if viol > self.violation_rtol:
            shrink = ConstraintSet.ratio_test(vals, li, ui) if viol <= self.shrink_max_violation else None
            if shrink is None:
                why = ("exceeds the shrink threshold" if viol > self.shrink_max_violation
                       else "dr = 0 is itself infeasible, so no scaling can help")
                return SparseStep(False, "limit_violation", None, None, iterations=res.iterations,
                                  solve_time_s=res.solve_time_s, total_time_s=time.perf_counter() - t0,
                                  max_violation=viol, message=f"step breaks a limit by {viol:.2e} (relative); {why}",
                                  qp=res)
            alpha = shrink
            dr = alpha * dr
            vals = alpha * vals
            new = self._violation(vals, li, ui)
            if new > self.violation_rtol:
                return SparseStep(False, "limit_violation", None, None, iterations=res.iterations,
                                  solve_time_s=res.solve_time_s, total_time_s=time.perf_counter() - t0,
                                  max_violation=new, message=f"still {new:.2e} after scaling by {alpha}", qp=res)
            msg += f"; scaled by alpha={alpha:.12f} to remove a {viol:.1e} relative violation"
            viol, status = new, "ok_shrunk"
        z_pred = None
        if nz:
            z_pred = z + (vals[self.blocks["limit"]] if "limit" in self.blocks else self.model.response(dr)[1])
        return SparseStep(True, status, dr, z_pred, iterations=res.iterations, solve_time_s=res.solve_time_s,
                          total_time_s=time.perf_counter() - t0, max_violation=viol, alpha=alpha, message=msg, qp=res)

    def _violation(self, vals: np.ndarray, l: np.ndarray, u: np.ndarray) -> float:
        if vals.size == 0:
            return 0.0
        return float(np.max(np.maximum(np.maximum(l - vals, vals - u), 0.0) / self.scale, initial=0.0))

    # ---- accuracy --------------------------------------------------------------------
    def kkt(self, error: np.ndarray, z_measured: np.ndarray | None, x: np.ndarray, y: np.ndarray) -> Any:
        """qp.kkt_residual of the sparse QP at (x, y) for this trial's data."""
        from .qp import kkt_residual

        z = np.zeros(self.p * self.nz) if z_measured is None else z_measured
        l, u = self.bounds(z)
        return kkt_residual(self.H, self.linear_term(error), self.A, l, u, x, y)

    def condensed_stationarity(self, error: np.ndarray, dr: np.ndarray, y_ineq: np.ndarray) -> tuple[float, float]:
        """(||grad||_inf, scale) of the condensed Lagrangian at (dr, y_ineq), matrix-free.

        grad = R dr + P_D' Q (P_D dr - e_D) + Pz' y_lim + (D Pz)' y_rate + y_step: the
        stationarity condition of the condensed QP (Eqs. 16, 28) with the multipliers of the
        inequality rows, which are the same in both formulations. scale = max(1, the largest
        of the three terms' inf-norms).
        """
        e = self._check(error, self.p * self.ny, "error")
        dr = self._check(dr, self.model.n_r, "dr")
        y_ineq = self._check(y_ineq, self.n_ineq, "y_ineq")
        dy, _ = self.model.response(dr)
        kept = self.deletion.kept_rows
        wy = np.zeros(self.p * self.ny)
        wy[kept] = self.Qw @ (dy[kept] - e[kept])
        wz = np.zeros(self.p * self.nz)
        y_step = np.zeros(self.model.n_r)
        if "limit" in self.blocks:
            wz += y_ineq[self.blocks["limit"]]
        if self._has_rate:
            wz += self._Dd.T @ y_ineq[self.blocks["rate"]]
        if "step" in self.blocks:
            y_step = y_ineq[self.blocks["step"]]
        cost_grad = self.Rw @ dr + self.model.adjoint(wy, None)
        cons_grad = self.model.adjoint(None, wz) + y_step if self.nz else y_step
        grad = cost_grad + cons_grad
        scale = max(1.0, float(np.max(np.abs(cost_grad), initial=0.0)), float(np.max(np.abs(cons_grad), initial=0.0)))
        return float(np.max(np.abs(grad), initial=0.0)), scale

    @staticmethod
    def _check(v: Any, n: int, name: str) -> np.ndarray:
        return _check_vector(v, n, name, SparseFormulationError)
