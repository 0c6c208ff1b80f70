#!/usr/bin/env python3
"""Soak: 1,000 trials of the learning loop, faster than real time, watching memory and time.

    make soak                      (runs this with the project's ROS environment)
    tools/soak.py --trials 1000 --every 50 --out bench/soak.json

``sim_plant_node`` and ``ilc_node`` run in this one process under one multi-threaded
executor (as in the in-process tests), with an observer node that counts what is on the
wire. So that learning keeps running for every trial, the supervisor does not stop it
early (``max_trials`` = the trial count, ``error_tolerance 0``, ``divergence_trials 0``:
with measurement noise the error goes up and down from trial to trial and three rises in a
row would otherwise count as diverging),
and the plant adds white measurement noise (``noise_std``, default 1e-5 rad), so every
trial's QP has a real update to solve.

Every ``--every`` trials it prints the trial index, the resident memory (VmRSS from
/proc/self/status), the median wall time of the ILC update (the node's whole per-trial
step: error, QP, diagnostics, publishing) and of the whole trial (record to record) over
the last block, and the kept-sample RMS error. It writes everything to ``--out`` (JSON).

Exit status 1 on growth, defined as: the RSS grows more than ``--rss-growth-mb`` (20 MB)
from the middle to the end of the run, or the median trial time of the last 100 trials is
more than ``--time-factor`` (2) times that of trials 100-199. Exit status 2 if the loop
stalls (no trial for ``--stall-s`` seconds).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

REPO = Path(__file__).resolve().parents[1]


def _ros_defaults() -> None:
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.setdefault("ROS_DOMAIN_ID", "42")
    os.environ.pop("ROS_LOCALHOST_ONLY", None)
    paths = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    if sys.prefix not in paths:
        os.environ["AMENT_PREFIX_PATH"] = os.pathsep.join([sys.prefix] + paths)


def rss_mb() -> float:
    """Resident set size of this process, MB (VmRSS of /proc/self/status; ru_maxrss elsewhere)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


@dataclass
class SoakResult:
    """What a soak run measured; per-trial lists are indexed by trial."""

    trials: int
    update_ms: list[float] = field(default_factory=list)     # ILC per-trial step, wall ms
    trial_ms: list[float] = field(default_factory=list)      # record to record, wall ms
    rms: list[float] = field(default_factory=list)           # kept-sample RMS error, rad
    checkpoints: list[dict] = field(default_factory=list)    # every `every` trials
    counts: dict[str, int] = field(default_factory=dict)     # messages seen on the wire
    max_predicted_torque: float = 0.0   # N m, over every reference, by an independent lifting of the model
    max_applied_torque: float = 0.0     # N m, over every trial record
    settings: dict = field(default_factory=dict)
    wall_s: float = 0.0
    stalled: str = ""
    nodes_ok: bool = False              # both nodes still up at the end
    stop_reason: str = ""               # the supervisor's (the trial limit, at the last trial)


def run_soak(trials: int = 1000, every: int = 50, noise_std: float = 1e-5, stall_s: float = 30.0,
             on_checkpoint: Callable[[dict], None] | None = None, print_rows: bool = True) -> SoakResult:
    """Run the loop for ``trials`` learned trials in this process; see the module docstring.

    ``on_checkpoint(row)`` is called every ``every`` trials (and at the end) from the
    spinning thread; ``row`` holds trial, rss_mb, update_ms, trial_ms, rms.
    """
    _ros_defaults()
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import MultiThreadedExecutor
    from rclpy.parameter import Parameter
    from std_msgs.msg import Float64MultiArray

    import numpy as np

    from ilc_qp_ros.core.lifting import lift
    from ilc_qp_ros.core.models import reference_loop
    from ilc_qp_ros.node import IlcNode
    from ilc_qp_ros_msgs_py import (DIAGNOSTIC_NAME, DIAGNOSTICS_TOPIC, REFERENCE_TOPIC, TRIAL_RECORD_TOPIC,
                                    decode_reference, decode_trial_record, diagnostics_qos, reference_qos,
                                    trial_record_qos)
    from sim_plant.node import SimPlantNode

    # max_trials = trials: learning runs through the last trial and then stops (no overshoot)
    ilc_params = {"max_trials": trials, "error_tolerance": 0.0, "divergence_trials": 0, "record_timeout": 5.0}
    plant_params = {"noise_std": noise_std, "noise_seed": 1}
    result = SoakResult(trials, settings={"ilc": ilc_params, "plant": plant_params, "every": every})
    counts = result.counts = {"references": 0, "records": 0, "diagnostics": 0, "input_statuses": 0}
    t_record: list[float] = []

    with rclpy.Context() as ctx:
        # the observer first, then the ILC, then the plant, each matched before the next, so
        # that the observer sees every message from the first reference on
        obs = rclpy.create_node("soak_observer", context=ctx)
        models: dict[int, object] = {}  # the reference scenario, lifted independently (per p)

        def on_record(msg) -> None:
            counts["records"] += 1
            rec = decode_trial_record(msg)
            result.max_applied_torque = max(result.max_applied_torque, float(np.max(np.abs(rec.applied_torque))))
            now = time.perf_counter()
            if t_record:
                result.trial_ms.append(1e3 * (now - t_record[-1]))
            t_record[:] = [now]

        def on_diag(msg) -> None:
            for st in msg.status:
                counts["diagnostics" if st.name == DIAGNOSTIC_NAME else "input_statuses"] += 1

        def on_ref(msg) -> None:
            counts["references"] += 1
            r = decode_reference(msg).values
            model = models.get(r.size) or models.setdefault(r.size, lift(reference_loop({}), r.size))
            z = model.Pz @ r + model.z_free
            result.max_predicted_torque = max(result.max_predicted_torque, float(np.max(np.abs(z))))

        rec_qos, diag_qos = trial_record_qos(), diagnostics_qos()
        rec_qos.depth = diag_qos.depth = 1000
        obs.create_subscription(Float64MultiArray, TRIAL_RECORD_TOPIC, on_record, rec_qos)
        obs.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, on_diag, diag_qos)
        deep = reference_qos()
        deep.depth = 1000  # the publisher keeps one; a deeper reader queue counts every reference
        obs.create_subscription(Float64MultiArray, REFERENCE_TOPIC, on_ref, deep)

        def wait_for(cond, what: str) -> None:
            deadline = time.monotonic() + 30.0
            while not cond():
                if time.monotonic() > deadline:
                    raise RuntimeError(f"soak: {what} did not happen within 30 s")
                time.sleep(0.01)

        ilc = IlcNode(context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in ilc_params.items()])
        wait_for(lambda: ilc.pub_ref.get_subscription_count() >= 1 and ilc.pub_diag.get_subscription_count() >= 1,
                 "the observer matching the ILC")
        plant = SimPlantNode(context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in plant_params.items()])
        wait_for(lambda: plant.count_subscribers(TRIAL_RECORD_TOPIC) >= 2 and plant.count_publishers(REFERENCE_TOPIC) >= 1,
                 "the plant matching the ILC and the observer")
        result.settings["trial_duration_s"] = plant.params.p * plant.params.T
        nodes = (ilc, plant, obs)
        learn = ilc._learn

        def timed_learn(rec) -> None:  # the ILC's whole per-trial step
            t0 = time.perf_counter()
            learn(rec)
            result.update_ms.append(1e3 * (time.perf_counter() - t0))
            result.rms.append(ilc.supervisor.history[-1])

        ilc._learn = timed_learn
        ex = MultiThreadedExecutor(num_threads=3, context=ctx)
        for n in nodes:
            ex.add_node(n)
        if print_rows:
            print(f"{'trial':>6} {'RSS [MB]':>9} {'ILC update [ms]':>16} {'trial [ms]':>11} {'rms kept [rad]':>15}",
                  flush=True)
        t_start = time.monotonic()
        last_progress, last_n, next_report = t_start, 0, every

        def checkpoint(n: int) -> None:
            block = slice(max(0, n - every), n)
            row = {"trial": n - 1, "rss_mb": rss_mb(),
                   "update_ms": statistics.median(result.update_ms[block]),
                   "trial_ms": statistics.median(result.trial_ms[block]) if result.trial_ms[block] else float("nan"),
                   "rms": result.rms[n - 1], "wall_s": time.monotonic() - t_start}
            result.checkpoints.append(row)
            if print_rows:
                print(f"{row['trial']:>6} {row['rss_mb']:>9.1f} {row['update_ms']:>16.2f} {row['trial_ms']:>11.2f} "
                      f"{row['rms']:>15.3e}", flush=True)
            if on_checkpoint is not None:
                on_checkpoint(row)

        try:
            while len(result.update_ms) < trials:
                ex.spin_once(timeout_sec=0.05)
                n = len(result.update_ms)
                now = time.monotonic()
                if n != last_n:
                    last_progress, last_n = now, n
                elif now - last_progress > stall_s:
                    result.stalled = f"no trial learned for {stall_s:g} s after trial {n - 1}"
                    break
                if n >= next_report:
                    checkpoint(next_report)
                    next_report += every
            if not result.stalled and (not result.checkpoints or result.checkpoints[-1]["trial"] != trials - 1):
                checkpoint(trials)
            ros_wait = time.monotonic() + 0.5  # let the last messages reach the observer
            while time.monotonic() < ros_wait:
                ex.spin_once(timeout_sec=0.05)
            result.nodes_ok = all(n.context.ok() and n.handle is not None for n in nodes)
            result.stop_reason = ilc.supervisor.stopped
        finally:
            result.wall_s = time.monotonic() - t_start
            for n in nodes:
                ex.remove_node(n)
            ex.shutdown()
            for n in nodes:
                n.destroy_node()
    return result


def growth(result: SoakResult, rss_growth_mb: float = 20.0, time_factor: float = 2.0) -> list[str]:
    """The growth findings (empty if none); see the module docstring for the definitions."""
    out = []
    cps = result.checkpoints
    if len(cps) >= 2:
        mid = min(cps, key=lambda c: abs(c["trial"] - result.trials // 2))
        grown = cps[-1]["rss_mb"] - mid["rss_mb"]
        if grown > rss_growth_mb:
            out.append(f"RSS grew {grown:.1f} MB from trial {mid['trial']} to {cps[-1]['trial']} "
                       f"(limit {rss_growth_mb:g} MB)")
    t = result.trial_ms
    if len(t) >= 300:
        early, late = statistics.median(t[100:200]), statistics.median(t[-100:])
        if late > time_factor * early:
            out.append(f"median trial time of the last 100 trials {late:.2f} ms is more than {time_factor:g}x "
                       f"that of trials 100-199 ({early:.2f} ms)")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=1000)
    ap.add_argument("--every", type=int, default=50, help="print a row every N trials")
    ap.add_argument("--noise-std", type=float, default=1e-5, help="plant measurement noise, rad")
    ap.add_argument("--out", default=str(REPO / "bench" / "soak.json"))
    ap.add_argument("--rss-growth-mb", type=float, default=20.0)
    ap.add_argument("--time-factor", type=float, default=2.0)
    ap.add_argument("--stall-s", type=float, default=30.0)
    args = ap.parse_args(argv)
    res = run_soak(args.trials, args.every, args.noise_std, args.stall_s)
    findings = growth(res, args.rss_growth_mb, args.time_factor)
    summary = {
        "trials": res.trials, "learned": len(res.update_ms), "wall_s": res.wall_s,
        "real_time_factor": len(res.update_ms) * res.settings.get("trial_duration_s", 0.0) / res.wall_s
        if res.wall_s else None,
        "settings": res.settings, "counts": res.counts, "checkpoints": res.checkpoints,
        "update_ms": res.update_ms, "trial_ms": res.trial_ms, "rms": res.rms,
        "growth": findings, "stalled": res.stalled, "nodes_ok": res.nodes_ok, "stop_reason": res.stop_reason,
        "max_predicted_torque": res.max_predicted_torque, "max_applied_torque": res.max_applied_torque,
        "criteria": {"rss_growth_mb": args.rss_growth_mb, "time_factor": args.time_factor},
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(summary, indent=1))
    print(f"{len(res.update_ms)} trials in {res.wall_s:.1f} s ({summary['real_time_factor']:.1f}x real time); "
          f"messages: {res.counts}; max |u| predicted {res.max_predicted_torque:.2f} N m, applied "
          f"{res.max_applied_torque:.2f} N m; wrote {out}")
    if res.stalled:
        print(f"STALLED: {res.stalled}", file=sys.stderr)
        return 2
    for f in findings:
        print(f"GROWTH: {f}", file=sys.stderr)
    return 1 if findings else 0


if __name__ == "__main__":
    sys.exit(main())
