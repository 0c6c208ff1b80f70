"""QP solving behind one small interface (Section III of the paper).

Every QP here has the form of Eqs. (12)-(13), written as one two-sided inequality:

    minimise  1/2 x' H x + g' x   subject to   l <= A x <= u        (Eq. 12, 13)

(an equality row has l = u; a one-sided row uses -inf or +inf). In iterative learning
control H and A are fixed by the design and only g, l, u change from trial to trial, so a
solver is set up once (``setup``) and then solved per trial (``solve``), warm-started from
the previous trial's answer.

Dual convention (OSQP's): y_i > 0 when the upper bound of row i is active, y_i < 0 when the
lower bound is, and the KKT stationarity condition is H x + g + A' y = 0.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol, runtime_checkable

import numpy as np
import scipy.sparse as sp

__all__ = [
    "QPResult",
    "QPSolver",
    "QPSetupError",
    "KKTResidual",
    "OSQPSolver",
    "OSQP_SETTINGS",
    "kkt_residual",
    "make_solver",
    "register_solver",
    "SOLVERS",
]


class QPSetupError(ValueError):
    """Bad QP data (shapes, non-finite entries, l > u, a solve before setup)."""


@dataclass
class QPResult:
    """Outcome of one QP solve.

    Attributes:
        x: (n,) primal solution, or None when the solver produced none worth using.
        y: (m,) duals (sign convention in the module docstring), or None.
        status: solver status text, e.g. "solved", "solved inaccurate", "primal infeasible",
            "maximum iterations reached", "invalid bounds".
        ok: True only if the solver reports an optimal solution AND the independently
            recomputed residuals are within the solver's tolerance.
        iterations: solver iterations.
        solve_time_s: wall time of the solve call (data update + solve + polish), seconds.
        primal_residual: max_i violation of l <= A x <= u (inf-norm, absolute, units of A x).
        dual_residual: ||H x + g + A' y||_inf (absolute).
        message: human-readable detail (why not ok, polish outcome).
    """

    x: np.ndarray | None
    y: np.ndarray | None
    status: str
    ok: bool
    iterations: int = 0
    solve_time_s: float = 0.0
    primal_residual: float = float("nan")
    dual_residual: float = float("nan")
    message: str = ""
    info: dict[str, Any] = field(default_factory=dict, repr=False)


@runtime_checkable
class QPSolver(Protocol):
    """A QP backend: set up once per design, solved once per trial.

    ``setup(H, A, l, u)`` fixes H (n, n) symmetric positive semidefinite and A (m, n),
    dense or scipy.sparse; ``solve(g, l=None, u=None)`` updates the linear term and (when
    given) the bounds, solves warm-started and returns a QPResult. Implementations must
    never raise for an infeasible or failed solve: they return ok=False with a status.
    """

    name: str

    def setup(self, H: Any, A: Any, l: np.ndarray, u: np.ndarray) -> None: ...

    def solve(self, g: np.ndarray, l: np.ndarray | None = None, u: np.ndarray | None = None) -> QPResult: ...


@dataclass(frozen=True)
class KKTResidual:
    """Optimality measures of a candidate (x, y) for the QP of Eqs. (12)-(13), all inf-norms.

    Attributes:
        stationarity: ||H x + g + A' y||.
        primal: largest violation of l <= A x <= u (0 when feasible).
        complementarity: largest |y_i| * slack_i over active sides; a positive dual on an
            infinite bound counts as |y_i| (it cannot be complementary).
        dual_sign: largest wrong-sign dual part: y_i>0 requires a finite upper bound, y_i<0 a
            finite lower one (only nonzero on infinite bounds).
        scale: max(1, ||H x||, ||g||, ||A' y||), to form relative measures.
    """

    stationarity: float
    primal: float
    complementarity: float
    dual_sign: float
    scale: float

    @property
    def max(self) -> float:
        """The largest of the absolute measures."""
        return max(self.stationarity, self.primal, self.complementarity, self.dual_sign)

    @property
    def relative_stationarity(self) -> float:
        return self.stationarity / self.scale


def _as_matrix(M: Any, name: str) -> sp.csc_matrix:
    if sp.issparse(M):
        out = sp.csc_matrix(M, dtype=float)
    else:
        arr = np.asarray(M, dtype=float)
        if arr.ndim != 2:
            raise QPSetupError(f"{name} must be a 2-D matrix, got shape {arr.shape}")
        out = sp.csc_matrix(arr)
    if not np.all(np.isfinite(out.data)):
        raise QPSetupError(f"{name} has non-finite entries")
    return out


def _as_vector(v: Any, n: int, name: str, *, allow_inf: bool = False) -> np.ndarray:
    arr = np.asarray(v, dtype=float).reshape(-1) if np.ndim(v) else np.full(n, float(v))
    if arr.shape != (n,):
        raise QPSetupError(f"{name} has shape {arr.shape}, expected ({n},)")
    if allow_inf:
        if np.isnan(arr).any():
            raise QPSetupError(f"{name} contains NaN")
    elif not np.all(np.isfinite(arr)):
        raise QPSetupError(f"{name} has non-finite entries")
    return arr


def trial_inputs(g: Any, l: Any, u: Any, n: int, m: int, l_last: np.ndarray, u_last: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, "QPResult | None"]:
    """Check one trial's data for ``QPSolver.solve``: g (n,), l and u (m,) or None (keep the last).

    Returns (g, l, u, failure): ``failure`` is a not-ok QPResult when l > u somewhere (the QP is
    infeasible by construction), else None.
    """
    gv = _as_vector(g, n, "g")
    lv = l_last if l is None else _as_vector(l, m, "l", allow_inf=True)
    uv = u_last if u is None else _as_vector(u, m, "u", allow_inf=True)
    if np.any(lv > uv):
        bad = int(np.argmax(lv - uv))
        return gv, lv, uv, QPResult(None, None, "invalid bounds", False,
                                    message=f"l > u at row {bad} ({lv[bad]:.6g} > {uv[bad]:.6g}): "
                                            "infeasible by construction")
    return gv, lv, uv, None


def kkt_residual(H: Any, g: np.ndarray, A: Any, l: np.ndarray, u: np.ndarray, x: np.ndarray, y: np.ndarray) -> KKTResidual:
    """KKT residuals of (x, y) for min 1/2 x'Hx + g'x s.t. l <= A x <= u (Eqs. 12-13).

    Shapes: H (n, n), g (n,), A (m, n), l, u (m,) (entries may be +/-inf), x (n,), y (m,).
    Uses OSQP's dual sign convention (y > 0: upper bound active). Absolute values; see
    ``KKTResidual.scale`` for a relative form.
    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    g = np.asarray(g, dtype=float)
    l = np.asarray(l, dtype=float)
    u = np.asarray(u, dtype=float)
    Hx = H @ x
    Ax = A @ x
    Aty = A.T @ y
    Hx, Ax, Aty = (np.asarray(v).reshape(-1) for v in (Hx, Ax, Aty))
    stat = float(np.max(np.abs(Hx + g + Aty), initial=0.0))
    prim = float(np.max(np.maximum(l - Ax, Ax - u), initial=0.0))
    prim = max(prim, 0.0)
    y_up = np.maximum(y, 0.0)
    y_lo = np.maximum(-y, 0.0)
    up_fin = np.isfinite(u)
    lo_fin = np.isfinite(l)
    comp_up = np.where(up_fin, y_up * np.abs(np.where(up_fin, u, 0.0) - Ax), 0.0)
    comp_lo = np.where(lo_fin, y_lo * np.abs(Ax - np.where(lo_fin, l, 0.0)), 0.0)
    comp = float(np.max(np.maximum(comp_up, comp_lo), initial=0.0))
    sign = float(np.max(np.maximum(np.where(up_fin, 0.0, y_up), np.where(lo_fin, 0.0, y_lo)), initial=0.0))
    scale = max(1.0, float(np.max(np.abs(Hx), initial=0.0)), float(np.max(np.abs(g), initial=0.0)),
                float(np.max(np.abs(Aty), initial=0.0)))
    return KKTResidual(stationarity=stat, primal=prim, complementarity=comp, dual_sign=sign, scale=scale)


# Settings chosen by measurement on the reference loop (p = 100, s = 1e-3..1e-6, 300 rows):
# ADMM to 1e-9 followed by polishing (a KKT solve on the guessed active set) gives a
# solution accurate to ~1e-12 relative in a few hundred iterations; adaptive rho is
# essential for this badly conditioned H (condition number ~ ||P||^2 / s).
OSQP_SETTINGS: dict[str, Any] = {
    "eps_abs": 1e-9,
    "eps_rel": 1e-9,
    "eps_prim_inf": 1e-10,
    "eps_dual_inf": 1e-10,
    "max_iter": 20_000,
    "polishing": True,
    "polish_refine_iter": 10,
    "delta": 1e-10,
    "adaptive_rho": True,
    "adaptive_rho_interval": 25,
    "scaling": 10,
    "check_termination": 25,
    "warm_starting": True,
    "verbose": False,
}


class OSQPSolver:
    """OSQP (ADMM) backend, tuned for the ILC QP (see ``OSQP_SETTINGS``), osqp >= 1.0 API.

    ``ok`` requires status "solved" (never "solved inaccurate"), finite x and y, and
    independently recomputed residuals within ``residual_factor`` times OSQP's own
    termination tolerance ``eps_abs + eps_rel * scale``. After a failed solve the next one
    is cold-started (the warm start would be the failed iterate).
    """

    name = "osqp"

    def __init__(self, residual_factor: float = 10.0, normalise: bool = True, refine: bool = True,
                 refine_max: int = 3000, **settings: Any) -> None:
        import osqp  # noqa: F401  (imported here so the module imports without osqp)

        unknown = set(settings) - set(OSQP_SETTINGS) - {
            "rho", "sigma", "alpha", "time_limit", "scaled_termination", "adaptive_rho_tolerance",
            "adaptive_rho_fraction", "rho_is_vec", "linsys_solver", "check_dualgap",
        }
        if unknown:
            raise QPSetupError(f"OSQPSolver: unknown settings {sorted(unknown)}")
        self.settings: dict[str, Any] = {**OSQP_SETTINGS, **settings}
        self.residual_factor = float(residual_factor)
        self.normalise = bool(normalise)
        self.refine = bool(refine)
        self.refine_max = int(refine_max)
        self._H_dense: np.ndarray | None = None
        self._solver: Any = None
        self._H: sp.csc_matrix | None = None
        self._A: sp.csc_matrix | None = None
        self._l: np.ndarray | None = None
        self._u: np.ndarray | None = None
        self._cold = True
        self.setup_time_s = 0.0

    @property
    def n(self) -> int:
        return 0 if self._H is None else self._H.shape[0]

    @property
    def m(self) -> int:
        return 0 if self._A is None else self._A.shape[0]

    @staticmethod
    def _normaliser(g: np.ndarray, l: np.ndarray, u: np.ndarray) -> float:
        """1 / (size of this problem's answer): max |g| and the step the bounds force (l > 0 or u < 0)."""
        forced = max(float(np.max(l, initial=0.0)), float(-np.min(u, initial=0.0)), 0.0)
        size = max(float(np.max(np.abs(g), initial=0.0)), forced)
        return 1.0 / size if size > 0 and np.isfinite(size) else 1.0

    def _refine(self, x: np.ndarray, y: np.ndarray, g: np.ndarray, l: np.ndarray,
                u: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Exact KKT solve on OSQP's active set; returned only if it verifies, else None.

        ADMM's stationarity error e turns into a step error of about e / lambda_min(H), and
        lambda_min(H) is only s here. With the active set W read off OSQP's answer (OSQP's
        own polishing rule: upper active if u - Ax < y, lower if Ax - l < -y), solve
        [H A_W'; A_W 0] [x; y_W] = [-g; b_W] densely. Accept it only if every row is then
        feasible (to 1e-12 relative) and every active dual has the right sign: then all KKT
        conditions hold to rounding error. Dense, so only for n + |W| <= ``refine_max``.
        """
        if self._H_dense is None:
            return None
        Ax = self._A @ x
        up = (u - Ax) < y
        lo = ((Ax - l) < -y) & ~up
        W = np.flatnonzero(up | lo)
        n, k = x.size, W.size
        if n + k > self.refine_max:
            return None
        AW = self._A[W].toarray() if k else np.zeros((0, n))
        K = np.zeros((n + k, n + k))
        K[:n, :n] = self._H_dense
        K[:n, n:] = AW.T
        K[n:, :n] = AW
        rhs = np.concatenate([-g, np.where(up[W], u[W], l[W])])
        try:
            with np.errstate(all="ignore"):
                sol = np.linalg.solve(K, rhs)
        except np.linalg.LinAlgError:
            return None
        if not np.all(np.isfinite(sol)):
            return None
        x_new, yW = sol[:n], sol[n:]
        Ax_new = self._A @ x_new
        mag = max(float(np.max(np.abs(Ax_new), initial=0.0)), 1e-300)
        if np.max(np.maximum(l - Ax_new, Ax_new - u), initial=0.0) > 1e-12 * mag:
            return None
        ytol = 1e-12 * max(float(np.max(np.abs(yW), initial=0.0)), 1e-300)
        if np.any(yW[up[W]] < -ytol) or np.any(yW[lo[W]] > ytol):
            return None
        Hx_new, Aty = self._H_dense @ x_new, AW.T @ yW
        scale = max(float(np.max(np.abs(g), initial=0.0)), float(np.max(np.abs(Hx_new), initial=0.0)),
                    float(np.max(np.abs(Aty), initial=0.0)), 1e-300)
        if np.max(np.abs(Hx_new + g + Aty), initial=0.0) > 1e-9 * scale:
            return None
        y_new = np.zeros_like(y)
        y_new[W] = yW
        return x_new, y_new

    def setup(self, H: Any, A: Any, l: np.ndarray, u: np.ndarray) -> None:
        """Fix H (n, n) and A (m, n) for the design; l, u (m,) are initial bounds."""
        import osqp

        Hm = _as_matrix(H, "H")
        n = Hm.shape[0]
        if Hm.shape != (n, n):
            raise QPSetupError(f"H must be square, got shape {Hm.shape}")
        if abs(Hm - Hm.T).max() > 1e-10 * max(1.0, abs(Hm).max()):
            raise QPSetupError("H is not symmetric")
        Am = _as_matrix(A, "A")
        if Am.shape[1] != n:
            raise QPSetupError(f"A has {Am.shape[1]} columns, H is {n} x {n}")
        m = Am.shape[0]
        lv = _as_vector(l, m, "l", allow_inf=True)
        uv = _as_vector(u, m, "u", allow_inf=True)
        if np.any(lv > uv):
            raise QPSetupError("l > u in setup bounds")
        t0 = time.perf_counter()
        solver = osqp.OSQP()
        solver.setup(sp.triu(Hm, format="csc"), np.zeros(n), Am, _clip_inf(lv), _clip_inf(uv), **self.settings)
        self.setup_time_s = time.perf_counter() - t0
        self._solver, self._H, self._A, self._l, self._u = solver, Hm, Am, lv, uv
        self._H_dense = Hm.toarray() if (self.refine and n <= self.refine_max) else None
        self._cold = True

    def solve(self, g: np.ndarray, l: np.ndarray | None = None, u: np.ndarray | None = None) -> QPResult:
        """Update q=g (and l, u when given), solve warm-started, check status and residuals."""
        if self._solver is None:
            raise QPSetupError("OSQPSolver.solve called before setup")
        n, m = self.n, self.m
        gv, lv, uv, bad = trial_inputs(g, l, u, n, m, self._l, self._u)
        if bad is not None:
            return bad
        t0 = time.perf_counter()
        # Scale invariance: x(c g, c l, c u) = c x(g, l, u) and y scales alike. As learning
        # converges g -> 0 while the bounds stay O(limit), so OSQP's absolute tolerance would
        # swamp the answer; solving the problem normalised to max(|g|, step forced by the
        # bounds) = 1 makes every tolerance relative to the size of this trial's step.
        c = self._normaliser(gv, lv, uv) if self.normalise else 1.0
        # OSQP warm-starts from its previous (normalised) iterate: trial to trial the
        # normalised problems are alike, so that is a good guess; after a failure start cold.
        self._solver.update(q=gv * c, l=_clip_inf(lv * c), u=_clip_inf(uv * c))
        if self._cold:
            self._solver.warm_start(x=np.zeros(n), y=np.zeros(m))
        res = self._solver.solve(raise_error=False)
        self._l, self._u = lv, uv
        info = res.info
        status = str(info.status)
        x = np.array(res.x, dtype=float, copy=True) / c
        y = np.array(res.y, dtype=float, copy=True) / c
        meta = {"status_val": int(info.status_val), "status_polish": int(info.status_polish),
                "osqp_prim_res": float(info.prim_res), "osqp_dual_res": float(info.dual_res),
                "rho_updates": int(info.rho_updates), "obj_val": float(info.obj_val)}
        polish = {1: "polished", 0: "not polished", -1: "polish failed"}.get(int(info.status_polish), "polish ?")
        finite = bool(np.all(np.isfinite(x)) and np.all(np.isfinite(y)))
        refined = None
        if self.refine and finite and status in ("solved", "solved inaccurate", "maximum iterations reached"):
            refined = self._refine(x, y, gv, lv, uv)
        if status != "solved" and refined is not None:
            # A KKT point verified to rounding error is the optimum of a convex QP, however
            # ADMM got there; say where it came from.
            meta["osqp_status"] = status
            polish = f"recovered from OSQP '{status}' by the verified active-set solve"
            status = "solved"
        if status != "solved" or not finite:
            self._cold = True
            return QPResult(None, None, status, False, iterations=int(info.iter),
                            solve_time_s=time.perf_counter() - t0,
                            message=f"OSQP status '{status}' after {info.iter} iterations ({polish})", info=meta)
        if refined is not None:
            x, y = refined
        dt = time.perf_counter() - t0
        meta["refined"] = refined is not None
        Hx = self._H @ x
        Ax = self._A @ x
        Aty = self._A.T @ y
        prim = float(max(np.max(np.maximum(lv - Ax, Ax - uv), initial=0.0), 0.0))
        dual = float(np.max(np.abs(Hx + gv + Aty), initial=0.0))
        eps_a, eps_r = self.settings["eps_abs"], self.settings["eps_rel"]
        finite_z = np.clip(Ax, lv, uv)
        prim_tol = eps_a + eps_r * max(np.max(np.abs(Ax), initial=0.0), np.max(np.abs(finite_z), initial=0.0))
        dual_tol = eps_a + eps_r * max(np.max(np.abs(Hx), initial=0.0), np.max(np.abs(Aty), initial=0.0),
                                       np.max(np.abs(gv), initial=0.0))
        ok = prim <= self.residual_factor * prim_tol and dual <= self.residual_factor * dual_tol
        msg = f"{polish}{', active-set refined' if refined is not None else ''}; {info.iter} iterations"
        if not ok:
            msg = (f"OSQP said solved but recomputed residuals exceed tolerance: primal {prim:.2e} "
                   f"(tol {prim_tol:.1e}), dual {dual:.2e} (tol {dual_tol:.1e}); {polish}")
            self._cold = True
        else:
            self._cold = False
        return QPResult(x if ok else None, y if ok else None, status if ok else "residual check failed", ok,
                        iterations=int(info.iter), solve_time_s=dt, primal_residual=prim, dual_residual=dual,
                        message=msg, info=meta)


def _clip_inf(v: np.ndarray) -> np.ndarray:
    """OSQP treats |bound| >= 1e30 as infinite; np.inf works too but keep it explicit."""
    return np.clip(v, -1e30, 1e30)


def _backend(class_name: str) -> Callable[..., QPSolver]:
    """A factory for a backend of ``qp_backends`` (imported on first use: it imports this module)."""

    def factory(**options: Any) -> QPSolver:
        from . import qp_backends

        return getattr(qp_backends, class_name)(**options)

    factory.__name__ = class_name
    return factory


# "auto": DAQP up to qp_backends.AUTO_DENSE_MAX_N variables, the exact sparse active-set
# backend (PDAS) above, each falling back to another on failure (chosen from bench/run.py).
SOLVERS: dict[str, Callable[..., QPSolver]] = {
    "osqp": OSQPSolver,
    "daqp": _backend("DAQPSolver"),
    "clarabel": _backend("ClarabelSolver"),
    "pdas": _backend("PDASSolver"),
    "auto": _backend("AutoSolver"),
}


def register_solver(name: str, factory: Callable[..., QPSolver]) -> None:
    """Add a backend to ``make_solver``'s mapping (used by later backends: daqp, clarabel, sparse)."""
    SOLVERS[name] = factory


def make_solver(name: str | QPSolver = "osqp", **options: Any) -> QPSolver:
    """A fresh solver by name (``SOLVERS`` keys), or pass an existing QPSolver through."""
    if not isinstance(name, str):
        if isinstance(name, QPSolver):
            return name
        raise QPSetupError(f"make_solver: expected a solver name or a QPSolver, got {type(name).__name__}")
    try:
        factory = SOLVERS[name]
    except KeyError:
        raise QPSetupError(f"make_solver: unknown solver '{name}'; known: {sorted(SOLVERS)}") from None
    return factory(**options)
