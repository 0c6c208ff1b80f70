#!/usr/bin/env python3
"""Randomised stress of the exact active-set backend (pdas) on cold, heavily constrained trials.

Each trial is one update of the quadratic-cost law on the sparse formulation
(``SparseQuadraticCostILC``, the reference loop) with a fresh ``PDASSolver`` (cold: no
previous active set) and limits on everything at once: |u| <= 115 N m, a torque rate limit,
a step bound. The trial's data are random: a feasible current trial (its reference scaled
until the torque, its rate and a zero step meet every limit, so that the QP has a feasible
point) and an aggressive random desired trajectory (a sum of random sinusoids and steps,
amplitudes up to several times what the limits allow), so that the optimal step rides both
torque limits, the rate limit and the step bound. Random too: p, s, the rate limit, the step
bound.

Checked per trial, independently of the backend: the KKT conditions of the *condensed* QP
(dense lifted P, Pz of ``lifting.lift``; the backend solves the sparse one) at the returned
step and multipliers: stationarity, feasibility, complementarity and multiplier signs at
tight relative tolerances -- for a convex QP they prove the step optimal. Counted: trials
the backend handed to its seed (Clarabel) -- fallbacks, which must be 0 -- trials that
needed the globalised phase, and the active rows of each kind.

    bench/stress.py --trials 200 --seed 1        (also run by bench/run.py)
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
for _pkg in ("ilc_qp_ros", "sim_plant", "ilc_qp_ros_msgs_py"):
    if str(ROOT / _pkg) not in sys.path:
        sys.path.insert(0, str(ROOT / _pkg))

LIMIT = 115.0
P_CHOICES = (100, 200, 300)
KKT_RTOL = 1e-9     # relative stationarity of the condensed QP (its data are formed here, in double)


@dataclass
class StressTrial:
    """One cold trial's data: the law's settings and the trial (error e, torque z)."""

    p: int
    s: float
    rate: float          # N m / s
    step_bound: float    # rad
    e: np.ndarray
    z: np.ndarray


@dataclass
class StressResult:
    trials: int = 0
    ok: int = 0
    fallbacks: int = 0          # seed (Clarabel) used: must be 0
    globalised: int = 0         # trials the block iteration handed to the globalised phase
    kkt_failures: list[str] = field(default_factory=list)
    fallback_trials: list[int] = field(default_factory=list)
    active: dict[str, int] = field(default_factory=lambda: {"upper torque": 0, "lower torque": 0, "rate": 0,
                                                            "step": 0})
    all_kinds: int = 0          # trials with every kind of row above active
    times_ms: list[float] = field(default_factory=list)
    iterations: list[int] = field(default_factory=list)

    def summary(self) -> dict:
        t = np.array(self.times_ms) if self.times_ms else np.zeros(1)
        return {"trials": self.trials, "ok": self.ok, "fallbacks": self.fallbacks, "globalised": self.globalised,
                "kkt_failures": len(self.kkt_failures), "trials_with_every_kind_active": self.all_kinds,
                "active_rows": self.active, "median_ms": float(np.median(t)), "p90_ms": float(np.percentile(t, 90)),
                "max_ms": float(np.max(t)), "max_iterations": int(max(self.iterations, default=0)),
                "first_kkt_failure": self.kkt_failures[0] if self.kkt_failures else "",
                "fallback_trials": self.fallback_trials}


def _smooth(rng: np.random.Generator, p: int, n_sines: int, t: np.ndarray) -> np.ndarray:
    out = np.zeros(p)
    for _ in range(n_sines):
        f = rng.uniform(0.2, 3.0)
        out += rng.uniform(-1, 1) * np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
    return out


def make_trial(rng: np.random.Generator, lifted: dict) -> StressTrial:
    """A random cold trial; ``lifted`` caches lift(reference_loop(), p) per p.

    As the ILC meets it: a random desired trajectory whose torque exceeds the limit by a
    random factor (1.2 to 3) on both sides, the first reference its projection onto the
    torque and rate limits (Fig. 3, by DAQP on the condensed QP: independent of pdas), so the
    first trial rides both limits; its error is the trial's error.
    """
    from ilc_qp_ros.core.laws import Limits, project_feasible
    from ilc_qp_ros.core.lifting import lift
    from ilc_qp_ros.core.models import reference_loop

    p = int(rng.choice(P_CHOICES))
    if p not in lifted:
        lifted[p] = lift(reference_loop(), p)
    lm = lifted[p]
    dt = 0.01
    t = np.arange(1, p + 1) * dt
    rate = float(rng.uniform(2000.0, 8000.0))
    s = float(10.0 ** rng.uniform(-7, -3))
    ystar = _smooth(rng, p, int(rng.integers(2, 6)), t)
    ystar *= np.clip(1.0 - np.exp(-t / 0.1), 0, 1)          # from rest
    zd = lm.Pz @ ystar
    ystar *= rng.uniform(1.2, 3.0) * LIMIT / max(float(np.max(np.abs(zd))), 1e-9)
    lim = Limits(lower=-LIMIT, upper=LIMIT, rate_lower=-rate, rate_upper=rate)
    proj = project_feasible(lm, lim, ystar, dt=dt, solver="daqp")
    r = proj.r if proj.ok else np.zeros(p)
    y = lm.P @ r + lm.y_free
    z = lm.Pz @ r + lm.z_free
    e = ystar - y
    # the step bound: a random fraction of the largest entry of the step without it (DAQP on
    # the condensed QP), so that it binds
    from ilc_qp_ros.core.laws import QuadraticCostILC

    law = QuadraticCostILC(lm, s=s, deletion="every_other", limits=lim, dt=dt, solver="daqp",
                           warn_sampled_zero=False)
    res = law.update(e, z)
    if res.ok:
        big = float(np.max(np.abs(res.step)))
    else:
        PD = lm.P[1::2]
        big = float(np.max(np.abs(np.linalg.solve(PD.T @ PD + s * np.eye(p), PD.T @ e[1::2]))))
    step_bound = float(rng.uniform(0.3, 0.9) * big)
    return StressTrial(p, s, rate, step_bound, e, z)


def condensed_kkt(trial: StressTrial, lm, step: np.ndarray, y_ineq: np.ndarray, blocks: dict) -> str:
    """'' if (step, y) satisfies the condensed QP's KKT conditions (dense P, Pz), else what fails."""
    p, dt = trial.p, 0.01
    PD = lm.P[1::2]
    H = PD.T @ PD + trial.s * np.eye(p)
    g = -PD.T @ trial.e[1::2]
    Dm = np.eye(p) - np.eye(p, k=-1)
    A = np.vstack([lm.Pz, Dm @ lm.Pz, np.eye(p)])
    rate0 = Dm @ trial.z
    l = np.concatenate([-LIMIT - trial.z, -trial.rate * dt - rate0, np.full(p, -trial.step_bound)])
    u = np.concatenate([LIMIT - trial.z, trial.rate * dt - rate0, np.full(p, trial.step_bound)])
    order = [blocks["limit"], blocks["rate"], blocks["step"]]
    y = np.concatenate([y_ineq[b] for b in order])
    Hx, Ax, Aty = H @ step, A @ step, A.T @ y
    scale = max(np.max(np.abs(g)), np.max(np.abs(Hx)), np.max(np.abs(Aty)), 1e-300)
    bad = []
    stat = np.max(np.abs(Hx + g + Aty)) / scale
    if not stat <= KKT_RTOL:
        bad.append(f"stationarity {stat:.1e}")
    size = np.abs(A).sum(axis=1) * np.max(np.abs(step)) + np.abs(l) + np.abs(u)
    viol = np.max(np.maximum(np.maximum(l - Ax, Ax - u), 0.0) / size)
    if not viol <= 1e-12:
        bad.append(f"violation {viol:.1e}")
    ymax = max(np.max(np.abs(y)), 1e-300)
    slack = np.where(y > 0, u - Ax, np.where(y < 0, Ax - l, 0.0))
    comp = np.max(np.abs(y) / ymax * np.abs(slack) / size)
    if not comp <= 1e-9:
        bad.append(f"complementarity {comp:.1e}")
    return ", ".join(bad)


def run(n_trials: int = 200, seed: int = 1, *, verbose: bool = False) -> StressResult:
    """``n_trials`` cold trials from ``seed``; see the module docstring."""
    from ilc_qp_ros.core.laws import Limits, SparseQuadraticCostILC
    from ilc_qp_ros.core.models import reference_loop
    from ilc_qp_ros.core.qp import PDASSolver

    rng = np.random.default_rng(seed)
    lifted: dict = {}
    res = StressResult()
    loop = reference_loop()
    for j in range(n_trials):
        tr = make_trial(rng, lifted)
        lim = Limits(lower=-LIMIT, upper=LIMIT, rate_lower=-tr.rate, rate_upper=tr.rate, step_bound=tr.step_bound)
        solver = PDASSolver()
        law = SparseQuadraticCostILC(loop, tr.p, s=tr.s, deletion="every_other", limits=lim, dt=0.01, solver=solver)
        t0 = time.perf_counter()
        out = law.update(tr.e, tr.z)
        res.times_ms.append((time.perf_counter() - t0) * 1e3)
        res.trials += 1
        res.fallbacks += solver.seed_uses
        if solver.seed_uses:
            res.fallback_trials.append(j)
        if out.qp is not None:
            res.iterations.append(int(out.qp.iterations))
            res.globalised += int("globalised" in (out.qp.info.get("pdas_reason", "") or ""))
        if not out.ok or out.step is None:
            res.kkt_failures.append(f"trial {j}: not solved: {out.message[:200]}")
            continue
        res.ok += 1
        y_ineq = out.qp.y[law.n_eq:]
        why = condensed_kkt(tr, lifted[tr.p], out.step, y_ineq, law.blocks)
        if why:
            res.kkt_failures.append(f"trial {j}: {why}")
        lim_y, rate_y, step_y = (y_ineq[law.blocks[k]] for k in ("limit", "rate", "step"))
        kinds = {"upper torque": bool(np.any(lim_y > 0)), "lower torque": bool(np.any(lim_y < 0)),
                 "rate": bool(np.any(rate_y != 0)), "step": bool(np.any(step_y != 0))}
        for k, v in kinds.items():
            res.active[k] += int(v)
        res.all_kinds += int(all(kinds.values()))
        if verbose:
            print(f"{j:4d} p={tr.p} s={tr.s:.1e} {res.times_ms[-1]:8.1f} ms it={out.qp.iterations:4d} "
                  f"{'G' if 'globalised' in out.qp.info.get('pdas_reason', '') else ' '} {kinds} {why}", flush=True)
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=200)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--verbose", action="store_true")
    ap.add_argument("--json", action="store_true", help="end with one RESULT line (bench/run.py reads it)")
    args = ap.parse_args(argv)
    res = run(args.trials, args.seed, verbose=args.verbose)
    print(json.dumps(res.summary(), indent=1))
    if args.json:
        print("RESULT " + json.dumps({**res.summary(), "seed": args.seed}))
    return 0 if (res.fallbacks == 0 and not res.kkt_failures) else 1


if __name__ == "__main__":
    sys.exit(main())
