#!/usr/bin/env python3
"""Soak: the learning loop for many trials, plant at full speed, recorder attached.

    make soak                           (10,000 trials; runs this with the project's ROS environment)
    tools/soak.py --trials 10000 --every 500 --out bench/soak.json

``sim_plant_node`` (as fast as it can, white measurement noise ``--noise-std`` so every
trial's QP has a real update to solve), ``ilc_node`` and ``trial_recorder`` run as three
processes, as ``make demo`` starts them; an observer node in this process counts what is on
the wire (references, records, learning statuses, input statuses) and checks every published
reference against an independent lifting of the model (its predicted torque must stay within
the limits). So that learning runs for every trial, the supervisor does not stop it early
(``max_trials`` = the trial count, ``error_tolerance`` 0, ``divergence_trials`` 0).

Every ``--every`` trials it prints the trial index, the resident memory of each process
(VmRSS from /proc/<pid>/status), the median ILC update time (``update_ms`` of the ILC's
diagnostics: error, supervisor and QP step), the median trial time (record to record) and
the loop latency (a record arriving -> the next reference arriving, as the observer sees
them), and the kept-sample RMS error. At the end it counts the bag: every trial's record and
p + 1 joint states must be in it. It writes everything to ``--out`` (JSON).

Exit status 2 if the loop stalls (no trial for ``--stall-s`` seconds; recoveries by the ILC's
record timeout are counted, not stalls), 1 on growth: a process's RSS grows more than
``--rss-growth-mb`` (20 MB) from the middle to the end of the run, or the median trial time
of the last 10 % of the trials is more than ``--time-factor`` (2) times that of the second
10 %, or on an incomplete bag or traffic. SIGINT/SIGTERM stop it and its processes.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from procs import Children, guarded, ros_defaults  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
LIMIT = 115.0

ros_defaults()


def rss_mb(pid: int) -> float:
    """Resident set size of a process, MB (VmRSS of /proc/<pid>/status)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


@dataclass
class SoakResult:
    """What a soak run measured; per-trial lists are indexed by trial."""

    trials: int
    update_ms: list[float] = field(default_factory=list)     # ILC update (from its diagnostics), ms
    trial_ms: list[float] = field(default_factory=list)      # record to record, wall ms
    latency_ms: list[float] = field(default_factory=list)    # record j -> reference j + 1, wall ms
    rms: list[float] = field(default_factory=list)           # kept-sample RMS error, rad
    checkpoints: list[dict] = field(default_factory=list)    # every `every` trials
    counts: dict[str, int] = field(default_factory=dict)     # messages seen on the wire
    bag_counts: dict[str, int] = field(default_factory=dict)
    max_predicted_torque: float = 0.0   # N m, over every reference, by an independent lifting of the model
    max_applied_torque: float = 0.0     # N m, over every trial record
    timeouts: int = 0                   # records the ILC stopped waiting for (its record timeout)
    settings: dict = field(default_factory=dict)
    wall_s: float = 0.0
    stalled: str = ""
    exit_codes: dict[str, int] = field(default_factory=dict)


def _exe(pkg: str, exe: str) -> list[str]:
    from ament_index_python.packages import get_package_prefix

    return [sys.executable, str(Path(get_package_prefix(pkg)) / "lib" / pkg / exe)]


def run_soak(trials: int = 10_000, every: int = 500, noise_std: float = 1e-5, stall_s: float = 30.0,
             work: Path | None = None, print_rows: bool = True, joint_states_rate: float | None = None) -> SoakResult:
    """Run the loop for ``trials`` learned trials; see the module docstring."""
    import numpy as np
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from std_msgs.msg import Float64MultiArray

    from ilc_qp_ros.core.lifting import lift
    from ilc_qp_ros.core.models import reference_loop
    from ilc_qp_ros.node import STALL_STATUS_NAME
    from ilc_qp_ros_msgs_py import (
        DIAGNOSTIC_NAME,
        DIAGNOSTICS_TOPIC,
        REFERENCE_TOPIC,
        TRIAL_RECORD_TOPIC,
        decode_diagnostics,
        decode_reference,
        decode_trial_record,
        diagnostics_qos,
        lossless,
        reference_qos,
        trial_record_qos,
    )

    work = Path(work or tempfile.mkdtemp(prefix="ilc_soak_"))
    work.mkdir(parents=True, exist_ok=True)
    ilc_params = {"max_trials": trials, "error_tolerance": 0.0, "divergence_trials": 0, "wait_for_observers": 2,
                  "start_delay": 0.0}
    plant_params = {"noise_std": noise_std, "noise_seed": 1, "wait_for_observers": 1}
    if joint_states_rate is not None:
        plant_params["joint_states_rate"] = joint_states_rate
    result = SoakResult(trials, settings={"ilc": ilc_params, "plant": plant_params, "every": every,
                                          "work": str(work)})
    counts = result.counts = {"references": 0, "records": 0, "diagnostics": 0, "input_statuses": 0,
                              "stall_statuses": 0}
    t_record: list[float] = []
    model = lift(reference_loop({}), 100)

    def args(params: dict) -> list[str]:
        return [x for k, v in params.items() for x in ("-p", f"{k}:={v}")]

    with rclpy.Context() as ctx, Children() as children:
        obs = rclpy.create_node("soak_observer", context=ctx)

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
                if st.name == DIAGNOSTIC_NAME:
                    counts["diagnostics"] += 1
                    d = decode_diagnostics(msg)
                    result.rms.append(d.rms_error)
                    result.update_ms.append(float(d.extra.get("update_ms", "nan")))
                elif st.name == STALL_STATUS_NAME:
                    counts["stall_statuses"] += 1  # a stall at the noise floor is reported, and ends, now and then
                else:
                    counts["input_statuses"] += 1
                    kv = {v.key: v.value for v in st.values}
                    if kv.get("kind") == "timeout":
                        result.timeouts = max(result.timeouts, int(kv.get("count", 0)))

        def on_ref(msg) -> None:
            counts["references"] += 1
            if t_record:
                result.latency_ms.append(1e3 * (time.perf_counter() - t_record[-1]))
            r = decode_reference(msg).values
            z = model.Pz @ r + model.z_free
            result.max_predicted_torque = max(result.max_predicted_torque, float(np.max(np.abs(z))))

        obs.create_subscription(Float64MultiArray, TRIAL_RECORD_TOPIC, on_record, lossless(trial_record_qos()))
        obs.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, on_diag, lossless(diagnostics_qos()))
        obs.create_subscription(Float64MultiArray, REFERENCE_TOPIC, on_ref, lossless(reference_qos()))
        ex = rclpy.executors.SingleThreadedExecutor(context=ctx)
        ex.add_node(obs)
        bag_dir = work / "soak"
        pids = {
            "recorder": children.start("recorder", _exe("ilc_qp_ros", "trial_recorder") + ["--output", str(bag_dir)],
                                       work / "recorder.log").pid,
            "plant": children.start("plant", _exe("sim_plant", "sim_plant_node") + ["--ros-args"] + args(plant_params),
                                    work / "plant.log").pid,
            "ilc": children.start("ilc", _exe("ilc_qp_ros", "ilc_node") + ["--ros-args"] + args(ilc_params),
                                  work / "ilc.log").pid,
        }
        if print_rows:
            print(f"{'trial':>6} {'RSS ILC/plant/rec [MB]':>23} {'update [ms]':>12} {'trial [ms]':>11} "
                  f"{'latency [ms]':>13} {'rms kept [rad]':>15}", flush=True)
        t_start = time.monotonic()
        last_progress, last_n, next_report = t_start, 0, every

        def checkpoint(n: int) -> None:
            block = slice(max(0, n - every), n)
            row = {"trial": n - 1, "rss_mb": {k: rss_mb(pid) for k, pid in pids.items()},
                   "update_ms": statistics.median(result.update_ms[block]),
                   "trial_ms": statistics.median(result.trial_ms[block]) if result.trial_ms[block] else float("nan"),
                   "latency_ms": statistics.median(result.latency_ms[block]) if result.latency_ms[block] else
                   float("nan"), "rms": result.rms[n - 1], "wall_s": time.monotonic() - t_start,
                   "timeouts": result.timeouts}
            result.checkpoints.append(row)
            if print_rows:
                rss = "/".join(f"{row['rss_mb'][k]:.0f}" for k in ("ilc", "plant", "recorder"))
                print(f"{row['trial']:>6} {rss:>23} {row['update_ms']:>12.2f} {row['trial_ms']:>11.2f} "
                      f"{row['latency_ms']:>13.2f} {row['rms']:>15.3e}", flush=True)

        try:
            while len(result.rms) < trials:
                ex.spin_once(timeout_sec=0.05)
                n = len(result.rms)
                now = time.monotonic()
                if n != last_n:
                    last_progress, last_n = now, n
                elif now - last_progress > stall_s:
                    result.stalled = f"no trial learned for {stall_s:g} s after trial {n - 1}"
                    break
                dead = children.dead()
                if dead:
                    result.stalled = f"{dead[0][0]} exited with status {dead[0][1]} after trial {n - 1}"
                    break
                if n >= next_report:
                    checkpoint(next_report)
                    next_report += every
            if not result.stalled and (not result.checkpoints or result.checkpoints[-1]["trial"] != trials - 1):
                checkpoint(trials)
            end = time.monotonic() + 1.0  # let the last messages reach the observer and the recorder
            while time.monotonic() < end:
                ex.spin_once(timeout_sec=0.05)
        finally:
            result.wall_s = time.monotonic() - t_start
            result.exit_codes = children.stop_all()
            ex.shutdown()
    bag = bag_dir / "soak.mcap"
    if bag.is_file():
        from demo import count_bag

        result.bag_counts = count_bag(bag)
    return result


def findings(result: SoakResult, rss_growth_mb: float = 20.0, time_factor: float = 2.0) -> list[str]:
    """What is wrong with a run (empty if nothing): growth, incomplete traffic or bag, unclean exits."""
    from ilc_qp_ros_msgs_py import JOINT_STATES_TOPIC, TRIAL_RECORD_TOPIC, qualified

    out = []
    cps = result.checkpoints
    if len(cps) >= 2:
        mid = min(cps, key=lambda c: abs(c["trial"] - result.trials // 2))
        for proc in cps[-1]["rss_mb"]:
            grown = cps[-1]["rss_mb"][proc] - mid["rss_mb"][proc]
            if grown > rss_growth_mb:
                out.append(f"{proc}: RSS grew {grown:.1f} MB from trial {mid['trial']} to {cps[-1]['trial']} "
                           f"(limit {rss_growth_mb:g} MB)")
    t = result.trial_ms
    if len(t) >= 100:
        tenth = len(t) // 10
        early, late = statistics.median(t[tenth:2 * tenth]), statistics.median(t[-tenth:])
        if late > time_factor * early:
            out.append(f"median trial time of the last 10 % of the trials {late:.2f} ms is more than "
                       f"{time_factor:g}x that of the second 10 % ({early:.2f} ms)")
    learned = len(result.rms)
    if result.counts.get("records", 0) < learned or result.counts.get("diagnostics", 0) != learned:
        out.append(f"the observer saw {result.counts} for {learned} trials learned")
    if result.bag_counts.get(qualified(TRIAL_RECORD_TOPIC), 0) < learned:
        out.append(f"the bag holds {result.bag_counts.get(qualified(TRIAL_RECORD_TOPIC), 0)} trial records, "
                   f"{learned} learned")
    if result.bag_counts.get(qualified(JOINT_STATES_TOPIC), 0) < 101 * learned:
        out.append(f"the bag holds {result.bag_counts.get(qualified(JOINT_STATES_TOPIC), 0)} joint states, "
                   f"expected {101 * learned}")
    bad = {k: v for k, v in result.exit_codes.items() if v != 0}
    if bad:
        out.append(f"processes did not stop cleanly: {bad}")
    if result.max_predicted_torque > LIMIT * (1 + 1e-9):
        out.append(f"a reference predicted {result.max_predicted_torque:.6f} N m, past the {LIMIT} N m limit")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=10_000)
    ap.add_argument("--every", type=int, default=500, help="print a row every N trials")
    ap.add_argument("--noise-std", type=float, default=1e-5, help="plant measurement noise, rad")
    ap.add_argument("--out", default=str(REPO / "bench" / "soak.json"))
    ap.add_argument("--work", default=None, help="folder for the logs and the bag (default: a temporary one)")
    ap.add_argument("--rss-growth-mb", type=float, default=20.0)
    ap.add_argument("--time-factor", type=float, default=2.0)
    ap.add_argument("--stall-s", type=float, default=30.0)
    ap.add_argument("--joint-states-rate", type=float, default=None,
                    help="the plant's joint_states_rate, 1/s (default: the plant's): the pace the recorder must keep")
    a = ap.parse_args(argv)
    res = run_soak(a.trials, a.every, a.noise_std, a.stall_s, Path(a.work) if a.work else None,
                   joint_states_rate=a.joint_states_rate)
    found = findings(res, a.rss_growth_mb, a.time_factor)
    learned = len(res.rms)
    summary = {
        "trials": res.trials, "learned": learned, "wall_s": res.wall_s,
        "trials_per_s": learned / res.wall_s if res.wall_s else None,
        "settings": res.settings, "counts": res.counts, "bag_counts": res.bag_counts, "timeouts": res.timeouts,
        "checkpoints": res.checkpoints, "stalled": res.stalled, "exit_codes": res.exit_codes,
        "median_update_ms": statistics.median(res.update_ms) if res.update_ms else None,
        "median_trial_ms": statistics.median(res.trial_ms) if res.trial_ms else None,
        "median_latency_ms": statistics.median(res.latency_ms) if res.latency_ms else None,
        "rms_first_last": [res.rms[0], res.rms[-1]] if res.rms else None,
        "max_predicted_torque": res.max_predicted_torque, "max_applied_torque": res.max_applied_torque,
        "findings": found, "criteria": {"rss_growth_mb": a.rss_growth_mb, "time_factor": a.time_factor},
    }
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(summary, indent=1))
    print(f"{learned} trials in {res.wall_s:.1f} s ({summary['trials_per_s'] or 0:.1f} trials/s); stalls: "
          f"{'1: ' + res.stalled if res.stalled else 0}; record timeouts: {res.timeouts}; messages: {res.counts}; "
          f"bag: {res.bag_counts}; max |u| predicted {res.max_predicted_torque:.2f} N m, applied "
          f"{res.max_applied_torque:.2f} N m; wrote {out}")
    if res.stalled:
        print(f"STALLED: {res.stalled}", file=sys.stderr)
        return 2
    for f in found:
        print(f"FINDING: {f}", file=sys.stderr)
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(guarded(main, name="soak"))
