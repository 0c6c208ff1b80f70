"""The learning loop's own latency over ROS 2 (issue 6, point 4), used by bench/run.py.

sim_plant_node and ilc_node run as two processes (as ``ros2 run`` starts them), the plant
as fast as possible (real_time_factor 0). A third node in this process subscribes to the
plant's per-trial record (/sim_plant/trial: the last sample of trial j, complete) and to
the ILC's reference (/ilc/reference) and stamps each arrival with time.monotonic(). The
latency of trial j is t(reference for trial j+1 arrives) - t(record of trial j arrives):
what the plant waits between two trials -- DDS delivery, decoding, the ILC's update (the
QP), encoding and delivery back. The observer sits on the same host as both nodes, so it
sees each message when they do, to within DDS fan-out (tens of microseconds).

Every process runs with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and its own ROS_DOMAIN_ID.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _env(domain: int) -> dict[str, str]:
    env = dict(os.environ)
    env.pop("ROS_LOCALHOST_ONLY", None)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = str(domain)
    paths = [str(ROOT / p) for p in ("ilc_qp_ros", "sim_plant", "ilc_qp_ros_msgs_py")]
    env["PYTHONPATH"] = os.pathsep.join(paths + [env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return env


def measure(p: int = 100, trials: int = 20, solver: str = "auto", timeout_s: float = 120.0,
            formulation: str = "auto", trajectory: str = "") -> dict:
    """Run the loop for ``trials`` trials of p samples; returns a results.json record.

    For p != 100 the ILC gets a model file with that p (the reference loop otherwise);
    ``formulation`` auto means condensed for p <= 2000 and sparse above (settings.py);
    ``trajectory`` '' means the ILC's default (optimal_rotation), min_jerk above p = 2000
    (optimal_rotation's design is dense in p).
    """
    from ilc_qp_ros.settings import CONDENSED_MAX_P

    form = formulation if formulation != "auto" else ("condensed" if p <= CONDENSED_MAX_P else "sparse")
    kind = trajectory or ("optimal_rotation" if p <= CONDENSED_MAX_P else "min_jerk")
    domain = random.randint(120, 220)
    env = _env(domain)
    os.environ.update({k: env[k] for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID")})
    os.environ.pop("ROS_LOCALHOST_ONLY", None)
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import Float64MultiArray

    from ilc_qp_ros_msgs_py import (
        REFERENCE_TOPIC,
        TRIAL_RECORD_TOPIC,
        ContractError,
        decode_reference,
        decode_trial_record,
        reference_qos,
        trial_record_qos,
    )

    rec: dict = {"backend": f"ros-loop({solver})", "formulation": form, "p": p, "trajectory": kind,
                 "what": "trial record j arrives -> reference j+1 arrives (observer node, same host)",
                 "median_ms": None, "p90_ms": None, "peak_mb": None, "kkt_residual": None, "max_violation": None}
    t_rec: dict[int, float] = {}
    t_ref: dict[int, float] = {}
    logs = Path(tempfile.mkdtemp(prefix="ilc_latency_"))
    ilc_args = ["-p", f"formulation:={form}", "-p", f"trajectory.kind:={kind}"]
    if p != 100:
        (logs / "model.yaml").write_text(f"p: {p}\n")
        ilc_args += ["-p", f"model_file:={logs / 'model.yaml'}"]
    procs = []
    with rclpy.Context() as ctx:
        node = rclpy.create_node("latency_probe", context=ctx)

        def on_record(msg: Float64MultiArray) -> None:
            t = time.monotonic()
            try:
                r = decode_trial_record(msg)
            except ContractError:
                return
            t_rec.setdefault(r.reference_index, t)

        def on_reference(msg: Float64MultiArray) -> None:
            t = time.monotonic()
            try:
                r = decode_reference(msg)
            except ContractError:
                return
            t_ref.setdefault(r.trial_index, t)

        node.create_subscription(Float64MultiArray, TRIAL_RECORD_TOPIC, on_record, trial_record_qos())
        node.create_subscription(Float64MultiArray, REFERENCE_TOPIC, on_reference, reference_qos())
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        cmds = {
            "sim_plant_node": [sys.executable, str(ROOT / "sim_plant" / "scripts" / "sim_plant_node"),
                               "--ros-args", "-p", "real_time_factor:=0.0", "-p", f"p:={p}"],
            "ilc_node": [sys.executable, str(ROOT / "ilc_qp_ros" / "scripts" / "ilc_node"), "--ros-args",
                         "-p", f"max_trials:={trials + 1}", "-p", f"solver:={solver}", *ilc_args],
        }
        try:
            for name, cmd in cmds.items():
                log = open(logs / f"{name}.log", "wb")
                procs.append(subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env,
                                              start_new_session=True))
            start = time.monotonic()
            while time.monotonic() - start < timeout_s:
                ex.spin_once(timeout_sec=0.05)
                done = [j for j in t_rec if j + 1 in t_ref]
                if len(done) >= trials:
                    break
                if any(pr.poll() is not None for pr in procs):
                    break
        finally:
            for pr in procs:
                if pr.poll() is None:
                    os.killpg(pr.pid, signal.SIGINT)
            for pr in procs:
                try:
                    pr.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    os.killpg(pr.pid, signal.SIGKILL)
                    pr.wait()
            ex.shutdown()
            node.destroy_node()
    lat = np.array([t_ref[j + 1] - t_rec[j] for j in sorted(t_rec) if j + 1 in t_ref]) * 1e3
    lat = lat[lat > 0]  # a reference published before its record arrived is not a loop latency
    rec["trials"] = int(lat.size)
    if lat.size:
        rec.update(median_ms=float(np.median(lat)), p90_ms=float(np.percentile(lat, 90)),
                   max_ms=float(np.max(lat)), status="ok" if lat.size >= trials else
                   f"only {lat.size} of {trials} trials (see logs in {logs})")
    else:
        tail = ""
        for f in sorted(logs.glob("*.log")):
            lines = f.read_text(errors="replace").strip().splitlines()
            tail += f"{f.name}: {' | '.join(lines[-2:])[:200]} "
        rec.update(status="no trial completed", skipped_reason=tail.strip() or "no output")
    rec["ros_domain_id"] = domain
    return rec


if __name__ == "__main__":
    print(measure(int(sys.argv[1]) if len(sys.argv) > 1 else 100,
                  trials=int(sys.argv[2]) if len(sys.argv) > 2 else 20))
