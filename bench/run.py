#!/usr/bin/env python3
"""Benchmark of the constrained-ILC update at p = 100 ... 100,000 (`make bench`).

Scenario (the paper's Section VII, sim_plant's defaults): the reference loop at the same
sample time T = 0.01 s over a longer time (p samples = p/100 s). Desired trajectory: the
Section VII optimal rotation (1 s, 100 samples, rides the 115 N m limit for ~38 % of the
time) played forward and back alternately, p/100 times -- at p = 100 it is the paper's.
Law: quadratic cost with s = 1e-6, every-other-sample deletion, |u| <= 115 N m at every
sample and |delta r| <= 1 rad (the paper's step bounds): 2p two-sided rows on p variables.

Learning on the model: r_0 = y*, y_j = P r_j + y_free, z_j = Pz r_j + z_free (by stepping
the loop's difference equation, identical to the lifted matrices; O(p) memory). The sequence of trials
(e_j, z_j) is produced once per p by the exact reference backend (DAQP on the condensed QP
for p <= 1000, the active-set backend on the sparse QP above) and every case replays the
same trials, so steps can be compared with the reference step.

Each case runs in its own process (clean peak memory, and a hard time cap):
  time      -- per trial, the law update: g, l, u, the solve, the safety check
               (QuadraticCostILC.update / SparseQuadraticCostILC.update; for the baselines
               the parameter update + solve); median and p90 over the trials.
  memory    -- peak resident set size of the case's process (resource.getrusage
               ru_maxrss, includes the solvers' C allocations) and the same after imports.
  accuracy  -- kkt_residual: the largest relative KKT residual (stationarity, complementarity,
               dual sign; qp.kkt_residual) over the trials; max_violation: largest violation
               of a limit by the returned step, relative to the limit, from an independent
               forward solve; step_err: max |step - reference step| / max |reference step|.

The machine is shared (2 cores): each row records the 1-, 5- and 15-minute load averages
before and after its case (``load_average``), the run its first and last (``machine``).

Writes bench/results.json (a list of objects) and prints a table; bench/summary.py prints
the README's tables from it.
"""

from __future__ import annotations

import argparse
import gc
import importlib.util
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(ROOT / "tools"))
for pkg in ("ilc_qp_ros", "sim_plant", "ilc_qp_ros_msgs_py"):
    sys.path.insert(0, str(ROOT / pkg))

from machine import cpu_model  # noqa: E402
from procs import Children, guarded  # noqa: E402  (tools/procs.py: no child outlives the benchmark)

S_GAIN = 1e-6
U_MAX = 115.0
STEP_BOUND = 1.0
P_VALUES = (100, 1000, 10_000, 100_000)
TRIALS = {100: 15, 1000: 15, 10_000: 15, 100_000: 15}   # the same at every p: medians comparable
CASE_TIMEOUT_S = {100: 300.0, 1000: 300.0, 10_000: 400.0, 100_000: 600.0}  # hard cap per case (killed)
CASE_BUDGET_S = {100: 60.0, 1000: 60.0, 10_000: 90.0, 100_000: 240.0}     # no new trial after this
STRESS_TRIALS = 200
STRESS_TIMEOUT_S = 1800.0

# (backend, formulation, largest p it is run at, reason when skipped above)
CASES = [
    ("daqp", "condensed", 1000, "condensed: dense p x p H and Pz (O(p^2) memory, O(p^3) set-up; 2.4 GB at p = 10,000)"),
    ("osqp", "condensed", 1000, "condensed: dense p x p H and Pz (O(p^2) memory, O(p^3) set-up)"),
    ("clarabel", "condensed", 1000, "condensed: dense p x p H and Pz (O(p^2) memory, O(p^3) set-up)"),
    ("auto", "condensed", 1000, "condensed: dense p x p H and Pz (O(p^2) memory, O(p^3) set-up)"),
    ("osqp-default", "condensed", 1000, "baseline: condensed, dense p x p matrices"),
    ("cvxpy-default", "condensed", 1000, "baseline: condensed, dense p x p matrices; cvxpy's canonicalisation "
                                         "of a dense p x p quadratic form is itself O(p^2) memory and slow"),
    ("pdas", "sparse", 100_000, ""),
    ("clarabel", "sparse", 100_000, ""),
    ("osqp", "sparse", 10_000, "OSQP on the sparse QP stops at its iteration limit at every p measured (no accurate "
                               "answer), and an iteration is O(p): skipped at p = 100,000"),
]


# --------------------------------------------------------------------------- machine
def machine() -> dict:
    cpu = cpu_model()
    blas = "unknown"
    try:
        cfg = np.show_config(mode="dicts")
        b = cfg["Build Dependencies"]["blas"]
        blas = f"{b.get('name')} {b.get('version', '')}".strip()
    except Exception:  # noqa: BLE001
        pass
    versions = {}
    for mod in ("numpy", "scipy", "osqp", "daqp", "clarabel", "cvxpy"):
        try:
            versions[mod] = __import__(mod).__version__
        except Exception:  # noqa: BLE001
            versions[mod] = None
    try:
        from importlib.metadata import version

        versions["daqp"] = versions["daqp"] or version("daqp")
    except Exception:  # noqa: BLE001
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "numpy_blas": blas, "platform": platform.platform(), "versions": versions}


# --------------------------------------------------------------------------- scenario
def desired(p: int) -> np.ndarray:
    from ilc_qp_ros.core.trajectory import optimal_rotation

    q = optimal_rotation(10.0, 1.0, 0.02, 0.01, 100, U_MAX).q
    return np.concatenate([q[1:] if j % 2 == 0 else q[-1] - q[1:] for j in range(p // 100)])


def limits():
    from ilc_qp_ros.core.laws import Limits

    return Limits.symmetric(U_MAX, step_bound=STEP_BOUND)


def rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# --------------------------------------------------------------------------- cases
def _outcome(res):
    """A law's UpdateResult as a case's update returns it: ok, status, step, the QP's x and y."""
    x = res.qp.x if res.qp is not None else None
    y = res.qp.y if res.qp is not None else None
    return res.ok, res.status if res.ok else f"{res.status}: {res.message}", res.step, x, y


class Condensed:
    """QuadraticCostILC (core/laws) with a QP backend from the registry (core/qp)."""

    def __init__(self, backend: str, p: int):
        from ilc_qp_ros.core.laws import QuadraticCostILC
        from ilc_qp_ros.core.lifting import lift
        from ilc_qp_ros.core.models import reference_loop
        from ilc_qp_ros.core.qp import make_solver

        solver = make_solver(backend)
        self.lm = lift(reference_loop(), p)
        self.law = QuadraticCostILC(self.lm, s=S_GAIN, deletion="every_other", limits=limits(),
                                    solver=solver, warn_sampled_zero=False)
        self.chosen = getattr(solver, "chosen", "")

    def update(self, e, z):
        res = self.last = self.law.update(e, z)
        return _outcome(res)

    def kkt(self, e, z, x, y):
        from ilc_qp_ros.core.qp import kkt_residual

        g = -self.law.G @ self.law.deletion.apply(e)
        l, u = self.law.constraints.bounds(z)
        return kkt_residual(self.law.H, g, self.law.constraints.A, l, u, x, y)


class OSQPDefault:
    """Baseline: the condensed QP handed to OSQP with its default settings (warm start on)."""

    def __init__(self, backend: str, p: int):
        import osqp
        import scipy.sparse as sp

        from ilc_qp_ros.core.deletion import Deletion
        from ilc_qp_ros.core.lifting import lift
        from ilc_qp_ros.core.models import reference_loop

        lm = lift(reference_loop(), p)
        self.dl = Deletion.every_other(p)
        PD = self.dl.rows(lm.P)
        self.H = PD.T @ PD + S_GAIN * np.eye(p)
        self.G = PD.T
        self.A = np.vstack([lm.Pz, np.eye(p)])
        self.Pz = lm.Pz
        self.p = p
        self.solver = osqp.OSQP()
        self.solver.setup(sp.triu(sp.csc_matrix(self.H), format="csc"), np.zeros(p), sp.csc_matrix(self.A),
                          -np.full(2 * p, 1e3), np.full(2 * p, 1e3), verbose=False)

    def data(self, e, z):
        g = -self.G @ self.dl.apply(e)
        l = np.concatenate([-U_MAX - z, -np.full(self.p, STEP_BOUND)])
        u = np.concatenate([U_MAX - z, np.full(self.p, STEP_BOUND)])
        return g, l, u

    def update(self, e, z):
        g, l, u = self.data(e, z)
        self.solver.update(q=g, l=l, u=u)
        res = self.solver.solve(raise_error=False)
        st = str(res.info.status)
        ok = st == "solved"
        x = None if res.x is None else np.array(res.x)
        y = None if res.y is None else np.array(res.y)
        return ok, st, x if ok else None, x, y

    def kkt(self, e, z, x, y):
        from ilc_qp_ros.core.qp import kkt_residual

        g, l, u = self.data(e, z)
        return kkt_residual(self.H, g, self.A, l, u, x, y)


class CvxpyDefault:
    """Baseline: the condensed QP written in cvxpy, parameters for e_D and z, default solver."""

    def __init__(self, backend: str, p: int):
        import cvxpy as cp

        from ilc_qp_ros.core.deletion import Deletion
        from ilc_qp_ros.core.lifting import lift
        from ilc_qp_ros.core.models import reference_loop

        lm = lift(reference_loop(), p)
        self.dl = Deletion.every_other(p)
        PD = self.dl.rows(lm.P)
        self.PD, self.Pz, self.p = PD, np.array(lm.Pz), p
        self.x = cp.Variable(p)
        self.eD = cp.Parameter(PD.shape[0])
        self.z = cp.Parameter(p)
        cost = 0.5 * cp.sum_squares(self.eD - PD @ self.x) + 0.5 * S_GAIN * cp.sum_squares(self.x)
        self.cons = [self.Pz @ self.x <= U_MAX - self.z, self.Pz @ self.x >= -U_MAX - self.z,
                     self.x <= STEP_BOUND, self.x >= -STEP_BOUND]
        self.prob = cp.Problem(cp.Minimize(cost), self.cons)
        self.chosen = ""

    def update(self, e, z):
        import cvxpy as cp

        self.eD.value = self.dl.apply(e)
        self.z.value = z
        try:
            self.prob.solve()
        except cp.error.SolverError as exc:
            return False, f"solver error: {exc}", None, None, None
        self.chosen = self.prob.solver_stats.solver_name
        st = self.prob.status
        if self.x.value is None:
            return False, st, None, None, None
        x = np.array(self.x.value)
        d = [np.asarray(c.dual_value) if c.dual_value is not None else np.zeros(self.p) for c in self.cons]
        y = np.concatenate([d[0] - d[1], d[2] - d[3]])
        return st == "optimal", st, x if st == "optimal" else None, x, y

    def kkt(self, e, z, x, y):
        from ilc_qp_ros.core.qp import kkt_residual

        H = self.PD.T @ self.PD + S_GAIN * np.eye(self.p)
        g = -self.PD.T @ self.dl.apply(e)
        A = np.vstack([self.Pz, np.eye(self.p)])
        l = np.concatenate([-U_MAX - z, -np.full(self.p, STEP_BOUND)])
        u = np.concatenate([U_MAX - z, np.full(self.p, STEP_BOUND)])
        return kkt_residual(H, g, A, l, u, x, y)


class Sparse:
    """SparseQuadraticCostILC (core/laws) with a backend."""

    def __init__(self, backend: str, p: int):
        from ilc_qp_ros.core.laws import SparseQuadraticCostILC
        from ilc_qp_ros.core.models import reference_loop

        self.q = SparseQuadraticCostILC(reference_loop(), p, s=S_GAIN, deletion="every_other", limits=limits(),
                                       solver=backend)
        self.chosen = ""

    def update(self, e, z):
        res = self.last = self.q.update(e, z)
        return _outcome(res)

    def kkt(self, e, z, x, y):
        return self.q.kkt(e, z, x, y)


def make_case(backend: str, formulation: str, p: int):
    if formulation == "sparse":
        return Sparse(backend, p)
    if backend == "osqp-default":
        return OSQPDefault(backend, p)
    if backend == "cvxpy-default":
        return CvxpyDefault(backend, p)
    return Condensed(backend, p)


class Forward:
    """The trial's outputs by stepping the loop's difference equation (models.StateSpace.simulate):
    independent of the QP's matrices, and O(p) memory (no banded model beside the law's own)."""

    def __init__(self, p: int):
        from ilc_qp_ros.core.lifting import relative_degree
        from ilc_qp_ros.core.models import reference_loop

        self.loop = reference_loop()
        self.p, self.m, self.ny = p, self.loop.m, self.loop.ny
        self.d = relative_degree(self.loop.y_system)
        self.offs = tuple(self.loop.z_offsets)
        self.N = max((p + self.d,) + tuple(p + o for o in self.offs))
        self._free = self._outputs(None)

    def _outputs(self, dr: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        w = np.zeros((self.N, self.m + self.loop.n_disturbances))
        if dr is not None:
            w[:self.p, :self.m] = np.asarray(dr, dtype=float).reshape(self.p, self.m)
        yall, _ = self.loop.system.simulate(w)
        p, d, ny = self.p, self.d, self.ny
        z = np.stack([yall[o:o + p, ny + i] for i, o in enumerate(self.offs)], axis=1)
        return yall[d:d + p, :ny].reshape(-1), z.reshape(-1)

    def free_response(self) -> tuple[np.ndarray, np.ndarray]:
        """(y_free, z_free): the outputs with r = 0."""
        return self._free

    def response(self, dr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(P dr, Pz dr): the outputs' changes."""
        y, z = self._outputs(dr)
        y0, z0 = self.free_response()
        return y - y0, z - z0


def violation(step: np.ndarray, z: np.ndarray, model) -> float:
    """Largest limit violation of z + Pz step and of the step bound, relative to the limit."""
    _, dz = model.response(step)
    zn = z + dz
    v = max(float(np.max(np.abs(zn))) - U_MAX, 0.0) / U_MAX
    return max(v, max(float(np.max(np.abs(step))) - STEP_BOUND, 0.0) / STEP_BOUND)


def run_case(backend: str, formulation: str, p: int, data_path: Path, write_data: bool) -> dict:
    """One (backend, formulation, p): set up, then the trials; returns the result record."""
    rss0 = rss_mb()
    model = Forward(p)
    y_free, z_free = model.free_response()
    ystar = desired(p)
    n_trials = TRIALS[p]
    rec: dict = {"backend": backend, "formulation": formulation, "p": p, "trial_seconds": p * 0.01,
                 "sample_time_s": 0.01}
    t0 = time.perf_counter()
    case = make_case(backend, formulation, p)
    rec["setup_ms"] = (time.perf_counter() - t0) * 1e3
    if write_data:
        E, Z, STEPS = [], [], []
        r = ystar.copy()
    else:
        d = np.load(data_path)
        E, Z, STEPS = list(d["E"]), list(d["Z"]), list(d["STEPS"])
        n_trials = min(n_trials, len(E))
    times, kkts, viols, errs, statuses, hows, iters = [], [], [], [], [], [], []
    gc_in_update = [0, 0.0]      # garbage collections that ran inside an update, and their time (s)
    gc_start: list[float] = []
    in_update = [False]

    def on_gc(phase: str, info: dict) -> None:
        if not in_update[0]:
            return
        if phase == "start":
            gc_start.append(time.perf_counter())
        elif gc_start:
            gc_in_update[0] += 1
            gc_in_update[1] += time.perf_counter() - gc_start.pop()

    gc.callbacks.append(on_gc)
    start = time.perf_counter()
    for j in range(n_trials):
        if time.perf_counter() - start > CASE_BUDGET_S[p]:
            statuses.append("budget")
            break
        if write_data:
            dy, dz = model.response(r)
            e, z = ystar - (dy + y_free), dz + z_free
        else:
            e, z = E[j], Z[j]
        in_update[0] = True
        t = time.perf_counter()
        ok, status, step, x, y = case.update(e, z)
        times.append(time.perf_counter() - t)
        in_update[0] = False
        statuses.append("ok" if ok else status)
        last = getattr(case, "last", None)
        if last is not None and last.qp is not None:
            info = last.qp.info
            hows.append("last active set" if info.get("last_active_set") else
                        f"seed {info.get('seed')}" if info.get("seeded") else
                        "refined" if info.get("refined") and "pdas_iterations" not in info else
                        str(info.get("backend", backend)))
            iters.append(int(last.iterations))
        if x is not None and y is not None:
            k = case.kkt(e, z, x, y)
            kkts.append(max(k.stationarity, k.complementarity, k.dual_sign) / k.scale)
        cand = step if step is not None else (x[:p] if x is not None else None)
        if cand is not None:
            viols.append(violation(cand, z, model))
        if write_data:
            if not ok:
                raise RuntimeError(f"the reference backend failed at trial {j}: {status}")
            E.append(e)
            Z.append(z)
            STEPS.append(step)
            r = r + step
        elif cand is not None:
            ref = STEPS[j]
            errs.append(float(np.max(np.abs(cand - ref)) / max(np.max(np.abs(ref)), 1e-300)))
    if write_data:
        np.savez(data_path, E=np.array(E), Z=np.array(Z), STEPS=np.array(STEPS))
        rec["rms_error_kept_first_last"] = [float(np.sqrt(np.mean(E[0][1::2] ** 2))),
                                            float(np.sqrt(np.mean(E[-1][1::2] ** 2)))]
    gc.callbacks.remove(on_gc)
    ms = np.array(times) * 1e3
    n_ok = sum(s == "ok" for s in statuses)
    rec["trial_ms"] = [round(float(v), 4) for v in ms]
    if hows:
        rec["trial_answer"] = hows          # per trial: "last active set", "refined", or the backend's own
        rec["trial_iterations"] = iters
    rec["gc_in_updates"] = {"collections": gc_in_update[0], "seconds": gc_in_update[1]}
    fails = [s for s in statuses if s not in ("ok", "budget")]
    rec.update({
        "trials": len(times), "trials_ok": n_ok,
        "median_ms": float(np.median(ms)) if ms.size else None,
        "p90_ms": float(np.percentile(ms, 90)) if ms.size else None,
        "first_ms": float(ms[0]) if ms.size else None,
        "max_ms": float(np.max(ms)) if ms.size else None,
        "peak_mb": rss_mb(), "baseline_mb": rss0, "memory_method": "ru_maxrss of the case's own process",
        "kkt_residual": float(np.max(kkts)) if kkts else None,
        "max_violation": float(np.max(viols)) if viols else None,
        "step_err": float(np.max(errs)) if errs else (0.0 if write_data else None),
        "status": "ok" if not fails else f"{len(fails)}/{len(times)} failed, first: {fails[0]}"[:200],
        "reference": write_data,
    })
    if "budget" in statuses:
        rec["status"] += f"; stopped after {len(times)} trials (time budget {CASE_BUDGET_S[p]:.0f} s)"
    solver = getattr(getattr(case, "q", None), "solver", None)
    if solver is not None and hasattr(solver, "seed_uses"):
        rec["seed_uses"] = int(solver.seed_uses)     # pdas: trials handed to its seed backend
    chosen = getattr(case, "chosen", "")
    if chosen:
        rec["chosen"] = chosen
    return rec


# --------------------------------------------------------------------------- driver
def _child(children: Children, name: str, cmd: list[str], timeout_s: float) -> tuple[str, str, float] | None:
    """Run one child to its end (stopped with the benchmark); (stdout, stderr, wall s) or None on timeout."""
    env = dict(os.environ, OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"))
    t0 = time.perf_counter()
    try:
        out = children.run(name, cmd, timeout_s=timeout_s, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           text=True, env=env)
    except subprocess.TimeoutExpired:
        return None
    return out.stdout or "", out.stderr or "", time.perf_counter() - t0


def _result_line(stdout: str) -> dict | None:
    for line in stdout.splitlines()[::-1]:
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    return None


def spawn(children: Children, backend: str, formulation: str, p: int, data: Path, write: bool) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--case", backend, formulation, str(p), str(data)]
    if write:
        cmd.append("--write-data")
    load0 = load_average()
    got = _child(children, f"case {backend} {formulation} {p}", cmd, CASE_TIMEOUT_S[p])
    load = {"before": load0, "after": load_average()}
    if got is None:
        return {"backend": backend, "formulation": formulation, "p": p, "status": "timeout",
                "skipped_reason": f"killed after {CASE_TIMEOUT_S[p]:.0f} s", "load_average": load}
    stdout, stderr, wall = got
    rec = _result_line(stdout)
    if rec is not None:
        rec["case_wall_s"] = wall
        rec["load_average"] = load
        return rec
    tail = (stderr or stdout).strip().splitlines()[-3:]
    return {"backend": backend, "formulation": formulation, "p": p, "status": "crashed",
            "skipped_reason": " | ".join(tail)[:300], "load_average": load}


def load_average() -> list[float]:
    """The machine's 1-, 5- and 15-minute load averages (other users' work included)."""
    return [round(v, 2) for v in os.getloadavg()]


def pdas_stress(children: Children, trials: int = STRESS_TRIALS) -> dict:
    """bench/stress.py in a child: cold, heavily constrained trials of the pdas backend."""
    got = _child(children, "pdas stress", [sys.executable, str(HERE / "stress.py"), "--trials", str(trials),
                                           "--json"], STRESS_TIMEOUT_S)
    rec: dict = {"backend": "pdas-stress", "formulation": "sparse", "p": "100-300",
                 "what": "cold, heavily constrained trials (bench/stress.py): fallbacks to the seed backend"}
    if got is None:
        return {**rec, "status": "timeout", "skipped_reason": f"killed after {STRESS_TIMEOUT_S:.0f} s"}
    res = _result_line(got[0])
    if res is None:
        return {**rec, "status": "crashed", "skipped_reason": " | ".join(got[1].strip().splitlines()[-3:])[:300]}
    rec.update(res)
    rec["status"] = "ok" if res["fallbacks"] == 0 and res["kkt_failures"] == 0 and res["ok"] == res["trials"] else \
        f"{res['trials'] - res['ok']} not solved, {res['fallbacks']} fallbacks, {res['kkt_failures']} KKT failures"
    return rec


def update_profile(children: Children) -> dict:
    """bench/profile_update.py in a child: the split of the p = 100 update."""
    got = _child(children, "profile", [sys.executable, str(HERE / "profile_update.py")], 600.0)
    res = _result_line(got[0]) if got is not None else None
    if res is None:
        return {"backend": "profile(auto)", "formulation": "condensed", "p": 100, "status": "failed",
                "skipped_reason": "" if got is None else " | ".join(got[1].strip().splitlines()[-3:])[:300]}
    res["status"] = "ok"
    return res


BASELINES = ("cvxpy-default", "osqp-default")


def add_ratios(rows: list[dict]) -> None:
    """Each row's speed-up over the baselines at the same p: baseline median / row median."""
    for r in rows:
        if str(r.get("backend", "")).startswith("ros-loop"):
            continue      # a loop latency, not an update: no ratio to a solver
        for b in BASELINES:
            base = next((x for x in rows if x.get("backend") == b and x.get("p") == r.get("p")
                         and x.get("median_ms")), None)
            if base is not None and r.get("median_ms"):
                r[f"speedup_vs_{b}"] = base["median_ms"] / r["median_ms"]


def ratio_table(rows: list[dict]) -> str:
    head = f"{'p':>7} {'formulation':<10} {'backend':<20} " + " ".join(f"{'x ' + b:>18}" for b in BASELINES)
    lines = [head, "-" * len(head)]
    for r in rows:
        if any(f"speedup_vs_{b}" in r for b in BASELINES) and r.get("backend") not in BASELINES \
                and "split_us" not in r:
            cells = " ".join(fmt(r.get(f"speedup_vs_{b}"), "18.3g") for b in BASELINES)
            lines.append(f"{r['p']:>7} {r['formulation']:<10} {r['backend']:<20} {cells}")
    return "\n".join(lines)


def loop_latency(children: Children) -> list[dict]:
    """The loop's latency over ROS (bench/latency.py), p = 100 and p = 10,000; 2 joints x p = 100 (the
    two-link arm, issue 16)."""
    out = []
    try:
        import latency
    except ImportError as exc:  # pragma: no cover - no ROS here
        return [{"backend": "ros-loop", "formulation": "condensed", "p": 100, "status": "skipped",
                 "skipped_reason": f"rclpy not importable: {exc}", "median_ms": None, "p90_ms": None,
                 "peak_mb": None, "kkt_residual": None, "max_violation": None}]
    load0 = load_average()
    try:
        rec = latency.measure(100, trials=20, children=children)
    except Exception as exc:  # noqa: BLE001 - report, do not lose the solver results
        rec = {"backend": "ros-loop(auto)", "formulation": "condensed", "p": 100, "status": "crashed",
               "skipped_reason": repr(exc)[:300], "median_ms": None, "p90_ms": None, "peak_mb": None,
               "kkt_residual": None, "max_violation": None}
    rec["load_average"] = {"before": load0, "after": load_average()}
    out.append(rec)
    print(table([rec]).splitlines()[-1], flush=True)
    load0 = load_average()
    try:  # p = 10,000: ilc_node on the sparse formulation (formulation auto), min_jerk desired trajectory
        rec = latency.measure(10_000, trials=5, timeout_s=600.0, children=children)
    except Exception as exc:  # noqa: BLE001
        rec = {"backend": "ros-loop(auto)", "formulation": "sparse", "p": 10_000, "status": "crashed",
               "skipped_reason": repr(exc)[:300], "median_ms": None, "p90_ms": None, "peak_mb": None,
               "kkt_residual": None, "max_violation": None}
    rec["load_average"] = {"before": load0, "after": load_average()}
    out.append(rec)
    print(table([rec]).splitlines()[-1], flush=True)
    for update in ("every_trial", "once"):  # 2 joints x p = 100: the two-link scenario (its model updated each way)
        try:
            load0 = load_average()
            rec = latency.measure(100, trials=10, timeout_s=300.0, joints=2, model_update=update, children=children)
        except Exception as exc:  # noqa: BLE001
            rec = {"backend": "ros-loop(auto)", "formulation": "condensed", "p": 100, "joints": 2,
                   "model_update": update, "status": "crashed", "skipped_reason": repr(exc)[:300], "median_ms": None,
                   "p90_ms": None, "peak_mb": None, "kkt_residual": None, "max_violation": None}
        rec["load_average"] = {"before": load0, "after": load_average()}
        out.append(rec)
        print(table([rec]).splitlines()[-1], flush=True)
    for r in out:
        r.setdefault("joints", 1)
    return out


def fmt(v, spec):
    return "-" if v is None else format(v, spec)


def table(rows: list[dict]) -> str:
    head = (f"{'p':>7} {'formulation':<10} {'backend':<20} {'median ms':>10} {'p90 ms':>10} {'setup ms':>10} "
            f"{'peak MB':>8} {'KKT rel':>8} {'viol rel':>8} {'step err':>8}  status")
    lines = [head, "-" * len(head)]
    for r in rows:
        if r.get("skipped_reason") and r.get("median_ms") is None:
            lines.append(f"{r['p']:>7} {r['formulation']:<10} {r['backend']:<20} {'skipped':>10}  "
                         f"{r['skipped_reason'][:90]}")
            continue
        chosen = r.get("chosen") and r["backend"] in ("auto", "cvxpy-default")
        name = r["backend"] + (f"({r['chosen']})" if chosen else "")
        if r.get("model_update"):
            name += f" {r['model_update']}"
        p_col = f"{r['joints']}x{r['p']}" if r.get("joints", 1) > 1 else str(r["p"])
        lines.append(f"{p_col:>7} {r['formulation']:<10} {name:<20} {fmt(r.get('median_ms'), '10.3f')} "
                     f"{fmt(r.get('p90_ms'), '10.3f')} {fmt(r.get('setup_ms'), '10.1f')} "
                     f"{fmt(r.get('peak_mb'), '8.0f')} "
                     f"{fmt(r.get('kkt_residual'), '8.1e')} {fmt(r.get('max_violation'), '8.1e')} "
                     f"{fmt(r.get('step_err'), '8.1e')}  {r.get('status', '')[:60]}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--case", nargs=4, metavar=("BACKEND", "FORMULATION", "P", "DATA"))
    ap.add_argument("--write-data", action="store_true")
    ap.add_argument("--p", type=int, nargs="*", default=list(P_VALUES), help="trial lengths to run")
    ap.add_argument("--out", default=str(HERE / "results.json"))
    ap.add_argument("--no-latency", action="store_true", help="skip the ROS loop latency (point 4)")
    ap.add_argument("--no-stress", action="store_true", help="skip the pdas stress (bench/stress.py)")
    ap.add_argument("--no-multijoint", action="store_true", help="skip the several-joint rows (bench/multijoint.py)")
    ap.add_argument("--stress-trials", type=int, default=STRESS_TRIALS)
    args = ap.parse_args(argv)
    if args.case:
        b, f, p, data = args.case
        rec = run_case(b, f, int(p), Path(data), args.write_data)
        print("RESULT " + json.dumps(rec))
        return 0
    with Children() as children:
        return _drive(args, children)


def _drive(args: argparse.Namespace, children: Children) -> int:
    mach = machine()
    mach["load_average_start"] = load_average()
    print(f"load average at the start: {mach['load_average_start']} (1, 5, 15 min; {mach['cores']} cores)")
    print(f"machine: {mach['cpu']}, {mach['cores']} cores, Python {mach['python']}, numpy BLAS {mach['numpy_blas']}")
    print("versions: " + ", ".join(f"{k} {v}" for k, v in mach["versions"].items()))
    print(f"scenario: reference loop, T = 0.01 s over p/100 s; desired = Section VII optimal rotation forward/back; "
          f"s = {S_GAIN:g}, every-other deletion, |u| <= {U_MAX} N m, |dr| <= {STEP_BOUND} rad\n")
    rows: list[dict] = []
    t_all = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for p in args.p:
            data = Path(tmp) / f"trials_p{p}.npz"
            ref = ("daqp", "condensed") if p <= 1000 else ("pdas", "sparse")
            order = [ref] + [(b, f) for b, f, _, _ in CASES if (b, f) != ref]
            for b, f in order:
                pmax, why = next((c[2], c[3]) for c in CASES if c[:2] == (b, f))
                if b == "cvxpy-default" and importlib.util.find_spec("cvxpy") is None:
                    rec = {"backend": b, "formulation": f, "p": p, "status": "skipped",
                           "skipped_reason": "cvxpy is not installed (bench-only dependency, cvxpy==1.9.3)"}
                elif p > pmax:
                    rec = {"backend": b, "formulation": f, "p": p, "status": "skipped", "skipped_reason": why,
                           "median_ms": None, "p90_ms": None, "peak_mb": None, "kkt_residual": None,
                           "max_violation": None}
                else:
                    rec = spawn(children, b, f, p, data, write=(b, f) == ref)
                    if (b, f) == ref and rec.get("status") in ("timeout", "crashed"):
                        print(f"reference case failed at p = {p}: {rec.get('skipped_reason')}", file=sys.stderr)
                for key in ("median_ms", "p90_ms", "peak_mb", "kkt_residual", "max_violation"):
                    rec.setdefault(key, None)
                rows.append(rec)
                print(table([rec]).splitlines()[-1], flush=True)
    if 100 in args.p:
        load0 = load_average()
        prof = update_profile(children)
        prof["load_average"] = {"before": load0, "after": load_average()}
        rows.append(prof)
        if prof.get("split_us"):
            print("p = 100 update, split of the update of median time (bench/profile_update.py):")
            for k, v in prof["split_us"].items():
                print(f"  {k:<20} {v:8.1f} us  {100 * prof['split_share'][k]:5.1f} %")
    if not args.no_stress:
        load0 = load_average()
        st = pdas_stress(children, args.stress_trials)
        st["load_average"] = {"before": load0, "after": load_average()}
        rows.append(st)
        print(f"pdas stress: {st.get('trials')} cold trials, {st.get('fallbacks')} fallbacks, "
              f"{st.get('kkt_failures')} KKT failures, globalised {st.get('globalised')}; {st.get('status')}",
              flush=True)
    if not args.no_latency:
        rows.extend(loop_latency(children))
    add_ratios(rows)
    if not args.no_multijoint:  # issue 16: the rows with a joints field (bench/multijoint.py, a process per row)
        import multijoint
        rows.extend(multijoint.rows())
    print(f"\nall cases in {time.perf_counter() - t_all:.0f} s\n")
    print(table([r for r in rows if r.get("backend") not in ("pdas-stress",) and "split_us" not in r]))
    print("\nspeed-up over the baselines measured in this run (baseline median / median):")
    print(ratio_table(rows))
    mach["load_average_end"] = load_average()
    mach["wall_s"] = time.perf_counter() - t_all
    print(f"load average at the end: {mach['load_average_end']}")
    for r in rows:
        r["machine"] = mach
    Path(args.out).write_text(json.dumps(rows, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(guarded(main))
