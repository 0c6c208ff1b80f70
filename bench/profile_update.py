#!/usr/bin/env python3
"""Where the time of one constrained-ILC update goes at p = 100 (the split in the README).

The update is ``QuadraticCostILC.update`` with the default backend (auto: DAQP on the
condensed QP) on the benchmark's trials (bench/run.py: the reference loop, the Section VII
rotation, s = 1e-6, every-other deletion, |u| <= 115 N m, |dr| <= 1 rad). Each part is
timed exclusively (its time minus that of the parts it calls) by wrapping the functions
that make it up, on every trial (reported: the split of the update of median time, and
each part's median and mean over all updates), repeated ``--repeats`` times (the trials replayed in
order, each repetition from a fresh law, so the warm starts are the benchmark's):

  input checks      -- the error and torque vectors checked (shape, finite)
  error and bounds  -- g = -P_D' e_D (Eq. 16) and the bounds of every row from z_j (Eq. 29)
  QP data           -- the QP layer's checks of g, l, u; the right-hand side and multipliers of
                       the KKT system of the last trial's active rows (active_set.LastActiveSet),
                       its product A x; DAQP's form of the bounds and duals when DAQP is asked
  solve             -- the exact KKT solve on the last trial's active rows (active_set.SchurKKT:
                       H's Cholesky factor and the kept Cholesky factor of the rows' Schur
                       complement, one step of iterative refinement and the final residual),
                       or DAQP itself (its Model.update and Model.solve) when those rows do not
                       give the optimum, and the KKT solves of a refinement (KKTSolver)
  acceptance check  -- the acceptance rule (core/qp/interface.py): on the last active set from
                       the KKT solve's residual and A x (QPProblem.inaccuracy_on_rows, compiled),
                       else the full KKT residuals, with the rare refinement's active-set
                       iteration (core/qp/active_set.py)
  safety check      -- the rows A delta of the step, the limit check, active rows, z_j + dz
  copies and the rest -- the Python between them: result objects, copies, calls

Also measured without any wrapper: the update's median and p90 (the benchmark's own
measure); the wrappers add about a microsecond per call, reported as ``overhead_us``.

    bench/profile_update.py [--repeats 40]    (bench/run.py runs it and keeps its RESULT line)
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
for _pkg in ("ilc_qp_ros", "sim_plant", "ilc_qp_ros_msgs_py"):
    sys.path.insert(0, str(ROOT / _pkg))

PARTS = ("input checks", "error and bounds", "QP data", "solve", "acceptance check", "safety check",
         "copies and the rest")


class Timer:
    """Exclusive times per part: a stack of (part, start, time spent in callees)."""

    def __init__(self) -> None:
        self.total = dict.fromkeys(PARTS, 0.0)
        self.calls = 0
        self._stack: list[list] = []

    def wrap(self, fn, part: str):
        @functools.wraps(fn)
        def inner(*a, **k):
            self._stack.append([part, time.perf_counter(), 0.0])
            try:
                return fn(*a, **k)
            finally:
                name, t0, inside = self._stack.pop()
                dt = time.perf_counter() - t0
                self.total[name] += dt - inside
                self.calls += 1
                if self._stack:
                    self._stack[-1][2] += dt
        return inner


class _ModelProxy:
    """DAQP's Model (a compiled class, not patchable) behind timed update/solve."""

    def __init__(self, model, timer: Timer) -> None:
        self._m = model
        self.update = timer.wrap(model.update, "solve")
        self.solve = timer.wrap(model.solve, "solve")


def trials(p: int = 100):
    """The benchmark's trials at p (bench/run.py's reference run, DAQP on the condensed QP)."""
    import tempfile

    import run as bench_run

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "trials.npz"
        bench_run.run_case("daqp", "condensed", p, path, True)
        d = np.load(path)
        return list(d["E"]), list(d["Z"])


def measure(repeats: int = 40, p: int = 100) -> dict:
    import run as bench_run

    from ilc_qp_ros.core.laws import condensed, constraints, quadratic, safety
    from ilc_qp_ros.core.qp import active_set, daqp
    from ilc_qp_ros.core.qp import interface as qpi

    E, Z = trials(p)
    # the update as the benchmark measures it, no wrappers
    plain = []
    for _ in range(repeats):
        case = bench_run.Condensed("auto", p)
        for e, z in zip(E, Z, strict=True):
            t0 = time.perf_counter()
            case.law.update(e, z)
            plain.append(time.perf_counter() - t0)
    timer = Timer()
    patches = [
        (quadratic.QuadraticCostILC, "update", "copies and the rest"),
        (condensed.CondensedLaw, "_inputs", "input checks"),
        (constraints.ConstraintSet, "bounds", "error and bounds"),
        (qpi.QPData, "trial", "QP data"),
        (active_set.LastActiveSet, "solve", "QP data"),
        (active_set.KKTSolver, "_solve_dense", "solve"),
        (active_set.SchurKKT, "solve", "solve"),
        (qpi.QPProblem, "inaccuracy_on_rows", "acceptance check"),
        (daqp.DAQPSolver, "_bounds", "QP data"),
        (daqp.DAQPSolver, "_duals", "QP data"),
        (qpi.QPProblem, "residuals", "acceptance check"),
        (active_set, "_pdas", "acceptance check"),
        (safety.SafetyCheck, "result", "safety check"),
    ]
    saved = []
    for owner, name, part in patches:
        fn = getattr(owner, name)
        saved.append((owner, name, fn))
        setattr(owner, name, timer.wrap(fn, part))
    from ilc_qp_ros.core import deletion as deletion_mod

    saved.append((deletion_mod.Deletion, "apply", deletion_mod.Deletion.apply))
    deletion_mod.Deletion.apply = timer.wrap(deletion_mod.Deletion.apply, "error and bounds")
    wrapped = []
    per_update: list[list[float]] = []
    n_updates = 0
    try:
        for _ in range(repeats):
            case = bench_run.Condensed("auto", p)
            prim = case.law._solver._primary
            prim._model = _ModelProxy(prim._model, timer)
            for e, z in zip(E, Z, strict=True):
                before = dict(timer.total)
                t0 = time.perf_counter()
                case.law.update(e, z)
                wrapped.append(time.perf_counter() - t0)
                per_update.append([timer.total[k] - before[k] for k in PARTS])
                n_updates += 1
    finally:
        for owner, name, fn in saved:
            setattr(owner, name, fn)
    plain_ms = np.array(plain) * 1e3
    parts = np.array(per_update) * 1e6                        # (updates, parts), microseconds
    # the split of a typical update: the update of median total (wrapped) time, and each
    # part's median over all updates; the mean includes the rare slow ones (a refinement)
    typical = int(np.argsort(np.array(wrapped))[len(wrapped) // 2])
    per = dict(zip(PARTS, (float(v) for v in parts[typical]), strict=True))
    per_median = dict(zip(PARTS, (float(v) for v in np.median(parts, axis=0)), strict=True))
    per_mean = dict(zip(PARTS, (float(v) for v in np.mean(parts, axis=0)), strict=True))
    wrapped_us = float(np.mean(wrapped)) * 1e6
    return {"backend": "profile(auto)", "formulation": "condensed", "p": p, "repeats": repeats,
            "updates": n_updates, "median_ms": float(np.median(plain_ms)), "p90_ms": float(np.percentile(plain_ms, 90)),
            "mean_us_unwrapped": float(np.mean(plain_ms)) * 1e3, "mean_us_wrapped": wrapped_us,
            "overhead_us": wrapped_us - float(np.mean(plain_ms)) * 1e3,
            "split_us": per, "split_share": {k: v / max(sum(per.values()), 1e-300) for k, v in per.items()},
            "split_median_us": per_median, "split_mean_us": per_mean,
            "what": "exclusive time of each part (wrapped functions), microseconds: split_us of the update of "
                    "median time, split_median_us each part's median, split_mean_us each part's mean over all "
                    "updates"}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=40)
    args = ap.parse_args(argv)
    rec = measure(args.repeats)
    print(f"{'part':<20} {'median update':>14} {'share':>7} {'median':>9} {'mean':>9}")
    for k in PARTS:
        print(f"{k:<20} {rec['split_us'][k]:11.1f} us {100 * rec['split_share'][k]:6.1f} % "
              f"{rec['split_median_us'][k]:6.1f} us {rec['split_mean_us'][k]:6.1f} us")
    print(f"update median {rec['median_ms'] * 1e3:.1f} us, p90 {rec['p90_ms'] * 1e3:.1f} us (unwrapped); "
          f"wrapper overhead {rec['overhead_us']:.1f} us per update")
    print("RESULT " + json.dumps(rec))
    return 0


if __name__ == "__main__":
    sys.exit(main())
