#!/usr/bin/env python3
"""Benchmark of the multi-joint constrained-ILC update: 2 joints x p = 100, 2 x 1,000, 6 x 5,000.

Model: a planar arm of J links (point masses at the link tips, reflected rotor inertia,
viscous friction, gravity) linearised along a nominal motion of every joint; each joint has
a first-order actuator lag (2-4 ms) and a digital PD controller on its own angle (derivative
by the difference of the last two samples, a state); the closed loop is ZOH-sampled at every
sample of the trial, so its matrices vary along the trajectory (core/models/ltv.py). States
per joint: angle, rate, torque, last angle (n = 4 J); y = angles, z = applied torques (lag
states, offset 1). Every joint's loop has a sampled zero near -3.4 (pole excess 3): per-joint
deletion of every other sample (lifting.unstable_zero_channels).

Law: quadratic cost, s = 1e-6 per joint, |torque_i| <= its own limit (LIMIT_SHARE = 0.9 of the
largest torque that joint needs for the desired output used as the reference, so that the first
command is projected onto the limits and rides them for much of the trial, and the learning's
corrections keep hundreds of rows active) and |delta r| <= 1 rad (Sec. VII's step bound);
learning on the model itself from the closest feasible first command (project_feasible),
TRIALS trials. Sparse: SparseMIMOQuadraticILC (its staged backend, core/qp/stage_ipm.py: a warm
active set, else the interior point by Riccati recursion); condensed reference (QuadraticCostILC
on lift_ltv, DAQP: an independent solver) where the dense p*J x p*J matrices fit (2 joints).

Each row runs in its own process (clean peak memory). Measured per trial: the update (g, l,
u, the QP, the safety check); memory: the process's peak RSS (ru_maxrss: the interpreter,
NumPy and the solvers' C allocations; no tracemalloc, whose tracing of every allocation
slows the interior point's per-sample loops tenfold); accuracy: largest limit violation of the returned steps
relative to that joint's limit (independent forward solve), largest relative KKT residual
(qp.kkt_residual of the sparse QP), step error against the condensed law (max |difference|
over the first condensed step's max |step|: the steps shrink as learning converges). One BLAS thread
(OPENBLAS_NUM_THREADS=1): the products are of n x n blocks, where threads only contend on
this 2-core machine.

Run by ``make bench`` (bench/run.py calls :func:`rows`); alone, ``.venv/bin/python bench/multijoint.py``
replaces the multi-joint rows (``joints`` field, backend pdas+stage) of bench/results.json.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
for pkg in ("ilc_qp_ros", "sim_plant", "ilc_qp_ros_msgs_py"):
    sys.path.insert(0, str(ROOT / pkg))

ROWS = [(2, 100, 0.01), (2, 1000, 0.002), (6, 5000, 0.001)]      # joints, p, sample time (s)
TRIALS = 12
S_GAIN = 1e-6
STEP_BOUND = 1.0
LIMIT_SHARE = 0.9    # each joint's torque limit: this share of the largest torque the desired output asks for
CONDENSED_MAX_VARS = 2000


# --------------------------------------------------------------------------- the arm
def arm_ltv(joints: int, p: int, dt: float):
    """The linearised closed loop of a PD-controlled planar arm with lagged actuators (module docstring)."""
    import scipy.linalg as sla

    from ilc_qp_ros.core.models import LTVSystem

    J = joints
    mass = np.linspace(8.0, 1.5, J)          # kg at each link tip
    length = np.linspace(0.5, 0.2, J)        # m
    rotor = np.linspace(2.0, 0.3, J)         # kg m^2, reflected rotor inertia
    friction = np.linspace(4.0, 0.8, J)      # N m s / rad
    lag = np.linspace(0.004, 0.002, J)       # s, actuator time constant
    t = np.arange(p + 1) * dt
    q_nom = 0.8 * np.sin(np.pi * t[:, None] / t[-1] * (1 + 0.2 * np.arange(J))[None, :])
    Lt = np.tril(np.ones((J, J)))            # absolute link angles = Lt @ joint angles
    beyond = np.cumsum(mass[::-1])[::-1]     # mass carried by link i
    idx = np.maximum.outer(np.arange(J), np.arange(J))
    wn = 2 * np.pi * 8.0                     # closed-loop bandwidth ~8 Hz
    nx = 4 * J
    A = np.zeros((p, nx, nx))
    B = np.zeros((p, nx, J))
    Cy = np.zeros((p + 1, J, nx))
    Cz = np.zeros((p + 1, J, nx))
    Cy[:, :, :J] = np.eye(J)
    Cz[:, :, 2 * J:3 * J] = np.eye(J)
    gains = None
    for k in range(p):
        th = Lt @ q_nom[k]
        Mabs = beyond[idx] * np.outer(length, length) * np.cos(np.subtract.outer(th, th))
        M = Lt.T @ Mabs @ Lt + np.diag(rotor)
        Gq = Lt.T @ np.diag(-9.81 * beyond * length * np.sin(th)) @ Lt      # d(gravity torque)/dq
        if gains is None:
            Kp, Kd = np.diag(M) * wn ** 2, np.diag(M) * 1.4 * wn            # tuned at the start pose
            gains = (Kp, Kd)
        Kp, Kd = gains
        Minv = np.linalg.inv(M)
        Ac = np.zeros((3 * J, 3 * J))
        Ac[:J, J:2 * J] = np.eye(J)
        Ac[J:2 * J, :J] = -Minv @ Gq
        Ac[J:2 * J, J:2 * J] = -Minv @ np.diag(friction)
        Ac[J:2 * J, 2 * J:] = Minv
        Ac[2 * J:, 2 * J:] = -np.diag(1 / lag)
        Bc = np.zeros((3 * J, J))
        Bc[2 * J:] = np.diag(1 / lag)
        E = sla.expm(np.block([[Ac, Bc], [np.zeros((J, 4 * J))]]) * dt)
        Ad, Bd = E[:3 * J, :3 * J], E[:3 * J, 3 * J:]
        # u(k) = Kp (r(k) - q(k)) - Kd (q(k) - q(k-1)) / dt; state [q, q', tau, q(k-1)]
        A[k, :3 * J, :3 * J] = Ad
        A[k, :3 * J, :J] += Bd @ (-np.diag(Kp) - np.diag(Kd) / dt)
        A[k, :3 * J, 3 * J:] = Bd @ np.diag(Kd) / dt
        A[k, 3 * J:, :J] = np.eye(J)
        B[k, :3 * J] = Bd @ np.diag(Kp)
    return LTVSystem.from_arrays(A, B, Cy, Cz, None, dt, z_names=tuple(f"torque[{i}]" for i in range(J)))


def desired(joints: int, p: int, dt: float) -> np.ndarray:
    """y*(1..p): a rest-to-rest bump of every joint (deviation from the nominal motion, rad)."""
    t = np.arange(1, p + 1) * dt
    shape = np.sin(np.pi * t / t[-1]) ** 2
    amp = 0.2 * (1 - 0.1 * np.arange(joints)) * (-1) ** np.arange(joints)
    return (shape[:, None] * amp[None, :]).reshape(-1)


# --------------------------------------------------------------------------- one row
def run_row(joints: int, p: int, dt: float) -> dict:
    from ilc_qp_ros.core.deletion import Deletion
    from ilc_qp_ros.core.laws import Limits, QuadraticCostILC, SparseMIMOQuadraticILC
    from ilc_qp_ros.core.lifting import unstable_zero_channels
    from ilc_qp_ros.core.models import lift_ltv
    from ilc_qp_ros.core.sparse_ltv import SparseLTVModel

    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    t0 = time.perf_counter()
    system = arm_ltv(joints, p, dt)
    t_model = time.perf_counter() - t0
    t0 = time.perf_counter()
    model = SparseLTVModel(system, p)
    ystar = desired(joints, p, dt)
    _, z_first = model.predict(ystar)
    u_max = LIMIT_SHARE * np.max(np.abs(z_first.reshape(p, joints)), axis=0)
    limits = Limits.symmetric(u_max, step_bound=STEP_BOUND)
    flags = unstable_zero_channels(system)
    deletion = Deletion.per_channel(flags, p)
    law = SparseMIMOQuadraticILC(model, s=np.full(joints, S_GAIN), deletion=deletion, limits=limits)
    setup_s = time.perf_counter() - t0
    first = law.project_feasible(limits, ystar)
    assert first.ok, first.message
    condensed = None
    if p * joints <= CONDENSED_MAX_VARS:
        lifted = lift_ltv(system, p)
        condensed = QuadraticCostILC(lifted, s=np.full(joints, S_GAIN), deletion=deletion, limits=limits,
                                     solver="daqp", warn_sampled_zero=False)
    r = first.r
    times, kkt, viol, step_err, active, iters = [], [], [], [], [], []
    ref_size = 0.0                                          # the condensed law's first step, max |.|
    for _ in range(TRIALS):
        y, z = model.predict(r)
        e = ystar - y
        ts = time.perf_counter()
        res = law.update(e, z)
        times.append(time.perf_counter() - ts)
        if not res.ok:
            raise RuntimeError(f"update refused: {res.status} {res.message}")
        kkt.append(law.kkt(e, z, res.qp.x, res.qp.y).relative)
        _, z_next = model.predict(r + res.step)             # independent forward solve
        viol.append(float(np.max(np.maximum(np.abs(z_next.reshape(p, joints)) - u_max, 0.0) / u_max)))
        active.append(int(np.count_nonzero(res.active)))
        iters.append(int(res.iterations))
        if condensed is not None:
            ref = condensed.update(e, z)
            ref_size = ref_size or float(np.max(np.abs(ref.step)))
            step_err.append(float(np.max(np.abs(res.step - ref.step))) / ref_size)
        r = r + res.step
    kk = law.stage_kkt
    e_kept = deletion.apply(ystar - model.predict(r)[0])
    e0_kept = deletion.apply(ystar - model.predict(first.r)[0])
    return {
        "joints": joints, "p": p, "dt": dt, "n_var": p * joints, "n_states": system.n_states,
        "qp_variables": int(law.H.shape[0]), "qp_rows": int(law.A.shape[0]),
        "formulation": "sparse LTV", "backend": "pdas+stage", "trials": TRIALS,
        "deleted_joints": [i for i, f in enumerate(flags) if f],
        "update_median_s": float(np.median(times)), "update_p90_s": float(np.percentile(times, 90)),
        "update_first_s": times[0], "update_times_s": times, "setup_s": setup_s, "model_build_s": t_model,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, "rss_after_imports_mb": rss0,
        "max_violation": max(viol), "kkt_residual": max(kkt),
        "step_err_vs_condensed": max(step_err) if step_err else None,
        "active_rows_median": float(np.median(active)), "iterations": iters,
        "kkt_fast_solves": kk.fast_solves if kk else None, "kkt_general_solves": kk.general_solves if kk else None,
        "ipm_uses": getattr(law.solver, "ipm_uses", None), "fallback_uses": getattr(law.solver, "fallback_uses", None),
        "active_rows_max": max(active),
        "rms_kept_error_first": float(np.sqrt(np.mean(e0_kept ** 2))),
        "rms_kept_error_last": float(np.sqrt(np.mean(e_kept ** 2))),
        "torque_limits": u_max.tolist(),
    }


# --------------------------------------------------------------------------- driver
def results_row(row: dict) -> dict:
    """A row of bench/results.json (bench/run.py's schema, with the ``joints`` field) from run_row's."""
    return {
        "backend": "pdas+stage", "formulation": "sparse LTV", "p": row["p"], "joints": row["joints"],
        "median_ms": 1e3 * row["update_median_s"], "p90_ms": 1e3 * row["update_p90_s"],
        "setup_ms": 1e3 * row["setup_s"], "peak_mb": row["peak_rss_mb"], "kkt_residual": row["kkt_residual"],
        "max_violation": row["max_violation"], "step_err": row["step_err_vs_condensed"], "status": "ok",
        "what": f"{row['joints']} joints x p = {row['p']}: update median over {row['trials']} trials, limits at "
                f"{LIMIT_SHARE:g} of the first command's peak torques (bench/multijoint.py)",
        **{k: v for k, v in row.items() if k not in ("p", "joints")},
    }


def rows(timeout_s: float = 3600.0) -> list[dict]:
    """Every row of ROWS, each in its own process (clean peak memory), as results.json rows."""
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    out = []
    for j, p, dt in ROWS:
        load0 = [round(v, 2) for v in os.getloadavg()]
        try:
            got = subprocess.run([sys.executable, __file__, "--row", f"{j},{p},{dt}"], env=env, capture_output=True,
                                 text=True, timeout=timeout_s)
        except subprocess.TimeoutExpired:
            got = None
        load = {"before": load0, "after": [round(v, 2) for v in os.getloadavg()]}
        if got is None or got.returncode != 0:
            why = "timeout" if got is None else " | ".join(got.stderr.strip().splitlines()[-3:])[:300]
            rec = {"backend": "pdas+stage", "formulation": "sparse LTV", "p": p, "joints": j, "status": "crashed",
                   "skipped_reason": why, "median_ms": None, "p90_ms": None, "peak_mb": None, "kkt_residual": None,
                   "max_violation": None}
        else:
            rec = results_row(json.loads(got.stdout.strip().splitlines()[-1]))
        rec["load_average"] = load
        out.append(rec)
        print(table(out[-1:]).splitlines()[-1], flush=True)
    return out


def table(rows: list[dict]) -> str:
    head = (f"{'joints':>6} {'p':>6} {'vars':>6} {'median s':>9} {'p90 s':>7} {'first s':>8} {'RSS MB':>7} "
            f"{'active':>6} {'violation':>9} {'KKT rel':>8} {'step err':>8} {'ipm':>4}  load")
    lines = [head, "-" * len(head)]
    for r in rows:
        if r.get("median_ms") is None:
            lines.append(f"{r['joints']:>6} {r['p']:>6} {r.get('status')}: {r.get('skipped_reason', '')[:80]}")
            continue
        se = "-" if r["step_err"] is None else f"{r['step_err']:.1e}"
        lines.append(f"{r['joints']:>6} {r['p']:>6} {r['n_var']:>6} {r['median_ms'] / 1e3:>9.3f} "
                     f"{r['p90_ms'] / 1e3:>7.3f} {r['update_first_s']:>8.2f} {r['peak_mb']:>7.0f} "
                     f"{r['active_rows_median']:>6.0f} {r['max_violation']:>9.1e} {r['kkt_residual']:>8.1e} {se:>8} "
                     f"{r['ipm_uses']:>4}  {r['load_average']['before']}")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--row", help="joints,p,dt: run one row in this process and print its JSON")
    ap.add_argument("--out", default=str(HERE / "results.json"),
                    help="results file whose multi-joint rows (joints > 1, backend pdas+stage) are replaced")
    args = ap.parse_args()
    if args.row:
        j, p, dt = args.row.split(",")
        print(json.dumps(run_row(int(j), int(p), float(dt))))
        return 0
    new = rows()
    path = Path(args.out)
    old = json.loads(path.read_text()) if path.is_file() else []
    kept = [r for r in old if not (r.get("joints", 1) > 1 and r.get("backend") == "pdas+stage")]
    mach = next((r["machine"] for r in kept if "machine" in r), None)
    for r in new:
        if mach is not None:
            r["machine"] = mach
    path.write_text(json.dumps(kept + new, indent=1) + "\n")
    print(table(new))
    print(f"wrote {len(new)} rows into {args.out}")
    return 0 if all(r.get("median_ms") is not None for r in new) else 1


if __name__ == "__main__":
    sys.exit(main())
