#!/usr/bin/env python3
"""The main job: the plant and the ILC node learn a scenario, recorded to MCAP, with figures.

    make demo [SCENARIO=feasible]      (runs this with the project's ROS environment)

Starts ``trial_recorder``, ``sim_plant_node`` and ``ilc_node`` as three processes, exactly
as ``ros2 run PKG EXE --ros-args --params-file FILE`` would (the executables under
``<prefix>/lib/<pkg>/``), prints one table row per trial from the ILC's diagnostics,
stops everything cleanly after the last trial and turns the bag into a report:
``bags/<scenario>/<scenario>.mcap`` and ``bags/<scenario>/report/``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SCENARIOS = ("feasible", "feasible-unconstrained", "infeasible", "contraction", "isometry")


def _ros_defaults() -> None:
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.setdefault("ROS_DOMAIN_ID", "42")
    os.environ.pop("ROS_LOCALHOST_ONLY", None)
    paths = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    if sys.prefix not in paths:
        os.environ["AMENT_PREFIX_PATH"] = os.pathsep.join([sys.prefix] + paths)


_ros_defaults()


def executable(pkg: str, exe: str) -> list[str]:
    """The command ``ros2 run pkg exe`` would start."""
    from ament_index_python.packages import get_package_prefix

    path = Path(get_package_prefix(pkg)) / "lib" / pkg / exe
    if not os.access(path, os.X_OK):
        raise SystemExit(f"{path} is missing or not executable: run 'make venv' first")
    return [sys.executable, str(path)]


def config(pkg: str, name: str) -> str:
    from ament_index_python.packages import get_package_share_directory

    path = Path(get_package_share_directory(pkg)) / "config" / name
    if not path.is_file():
        raise SystemExit(f"no parameter file {path}")
    return str(path)


class Monitor:
    """Subscribes to the ILC diagnostics and prints one row per trial."""

    HEADER = (
        f"{'trial':>5} {'rms kept [rad]':>14} {'rms all [rad]':>14} {'max|u| [Nm]':>11} "
        f"{'max|u_dem|':>10} {'sat':>4} {'qp status':>14} {'qp ms':>7}"
    )

    def __init__(self, context):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray

        from ilc_qp_ros_msgs_py import DIAGNOSTICS_TOPIC, diagnostics_qos

        self.node = rclpy.create_node("demo_monitor", context=context)
        self.rows: dict[int, object] = {}
        self.stopped_message = ""
        self.node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, self._on_diag, diagnostics_qos())

    def _on_diag(self, msg) -> None:
        from ilc_qp_ros_msgs_py import ContractError, decode_diagnostics

        try:
            d = decode_diagnostics(msg)
        except ContractError:
            return
        if d.trial in self.rows:
            return
        self.rows[d.trial] = d
        print(
            f"{d.trial:>5} {d.rms_error:>14.3e} {d.rms_error_all:>14.3e} {d.max_abs_torque:>11.2f} "
            f"{d.max_abs_torque_demand:>10.2f} {d.saturated_samples:>4} {d.qp_status:>14} {d.qp_solve_ms:>7.2f}",
            flush=True,
        )
        if d.extra.get("learning") == "stopped":
            self.stopped_message = d.message


def stop(procs: list[tuple[str, subprocess.Popen]], timeout_s: float = 15.0) -> dict[str, int]:
    codes = {}
    for name, proc in procs:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)
    for name, proc in procs:
        try:
            codes[name] = proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            codes[name] = proc.wait()
    return codes


def run(scenario: str, trials: int, timeout_s: float, out_root: Path, plant_params: str | None,
        extra_ilc_args: list[str]) -> int:
    import rclpy

    from ilc_qp_ros_msgs_py import TRIAL_RECORD_TOPIC

    out = out_root / scenario
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    logs = out / "logs"
    logs.mkdir()
    ilc_yaml = config("ilc_qp_ros", f"{scenario}.yaml")
    plant_yaml = plant_params or config("sim_plant", "default.yaml")
    commands = {
        "trial_recorder": executable("ilc_qp_ros", "trial_recorder") + ["--ros-args", "-p", f"output:={out}"],
        "sim_plant_node": executable("sim_plant", "sim_plant_node") + ["--ros-args", "--params-file", plant_yaml],
        "ilc_node": executable("ilc_qp_ros", "ilc_node")
        + ["--ros-args", "--params-file", ilc_yaml, "-p", f"max_trials:={trials}"] + extra_ilc_args,
    }
    print(f"scenario {scenario}: {trials} trials; ROS_DOMAIN_ID={os.environ['ROS_DOMAIN_ID']}, "
          f"discovery {os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE']}")
    print(f"  ILC parameters   {ilc_yaml}\n  plant parameters {plant_yaml}\n  logs             {logs}/")
    procs: list[tuple[str, subprocess.Popen]] = []
    status = 0
    with rclpy.Context() as ctx:
        monitor = Monitor(ctx)
        ex = rclpy.executors.SingleThreadedExecutor(context=ctx)
        ex.add_node(monitor.node)
        try:
            # Start in order and let DDS discovery see each node before the next starts: the
            # recorder's subscriptions, then the plant's publishers, then the ILC (which itself
            # waits start_delay before its first reference), so no trial goes unrecorded.
            ready = {
                "trial_recorder": lambda: monitor.node.count_subscribers(TRIAL_RECORD_TOPIC) >= 1,
                "sim_plant_node": lambda: monitor.node.count_publishers(TRIAL_RECORD_TOPIC) >= 1,
            }
            for name, cmd in commands.items():
                log = open(logs / f"{name}.log", "wb")
                procs.append((name, subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)))
                if name in ready:
                    deadline = time.monotonic() + 30.0
                    while not ready[name]() and time.monotonic() < deadline:
                        ex.spin_once(timeout_sec=0.05)
                    time.sleep(0.5)
            print(Monitor.HEADER)
            start = time.monotonic()
            while len(monitor.rows) < trials:
                ex.spin_once(timeout_sec=0.1)
                dead = [(n, p.returncode) for n, p in procs if p.poll() is not None]
                if dead:
                    print(f"error: {dead[0][0]} exited with status {dead[0][1]}; see {logs}/{dead[0][0]}.log")
                    status = 1
                    break
                if time.monotonic() - start > timeout_s:
                    print(f"error: only {len(monitor.rows)} of {trials} trials after {timeout_s:.0f} s")
                    status = 1
                    break
            end = time.monotonic() + 1.0  # let the recorder take the last messages
            while time.monotonic() < end:
                ex.spin_once(timeout_sec=0.05)
        finally:
            codes = stop(procs)
    for name, code in codes.items():
        if code not in (0, -signal.SIGINT):
            print(f"error: {name} exited with status {code}; see {logs}/{name}.log")
            status = 1
    if monitor.stopped_message:
        print(f"ILC: {monitor.stopped_message}")
    bag = out / f"{scenario}.mcap"
    if not bag.is_file():
        print(f"error: no bag at {bag}")
        return 1
    report = subprocess.run(executable("ilc_qp_ros", "ilc_report") + [str(bag), "--out", str(out / "report")])
    if report.returncode != 0:
        print("error: ilc_report failed")
        return 1
    print(f"bag    {bag}\nreport {out / 'report'}/")
    return status


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="feasible", choices=SCENARIOS)
    ap.add_argument("--trials", type=int, default=15, help="trials to run (default 15)")
    ap.add_argument("--timeout", type=float, default=180.0, help="seconds before giving up (default 180)")
    ap.add_argument("--out", type=Path, default=REPO / "bags", help="output root (default bags/)")
    ap.add_argument("--plant-params", default=None, help="plant YAML (default sim_plant's default.yaml)")
    ap.add_argument("--ilc-arg", action="append", default=[], help="extra -p NAME:=VALUE for ilc_node")
    a = ap.parse_args(argv)
    extra = [x for kv in a.ilc_arg for x in ("-p", kv)]
    return run(a.scenario, a.trials, a.timeout, a.out, a.plant_params, extra)


if __name__ == "__main__":
    sys.exit(main())
