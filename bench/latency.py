"""The learning loop's own latency over ROS 2 (issue 6, point 4), used by bench/run.py.

sim_plant_node and ilc_node run as two processes (as ``ros2 run`` starts them), the plant
as fast as possible (real_time_factor 0). A third node in this process subscribes to the
plant's per-trial record (/sim_plant/trial: the last sample of trial j, complete) and to
the ILC's reference (/ilc/reference) and stamps each arrival with the middleware's
received_timestamp (when the message reached this process, not when its callback ran: on a
busy machine the probe's executor can take a record and the next reference together, and a
callback-time stamp then reads a latency near zero). The latency of trial j is
t(reference for trial j+1 arrives) - t(record of trial j arrives): what the plant waits
between two trials -- DDS delivery, decoding, the ILC's update (the QP), encoding and
delivery back. The observer sits on the same host as both nodes, so it
sees each message when they do, to within DDS fan-out (tens of microseconds).

Every process runs with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and its own ROS_DOMAIN_ID
(``ILC_BENCH_DOMAIN_ID`` when set, else a random one in 120-220).
"""

from __future__ import annotations

import os
import random
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))
from procs import Children, guarded  # noqa: E402  (tools/procs.py: the nodes never outlive the benchmark)


def _env(domain: int) -> dict[str, str]:
    env = dict(os.environ)
    env.pop("ROS_LOCALHOST_ONLY", None)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = str(domain)
    paths = [str(ROOT / p) for p in ("ilc_qp_ros", "sim_plant", "ilc_qp_ros_msgs_py")]
    env["PYTHONPATH"] = os.pathsep.join(paths + [env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return env


#: Trials the ILC runs beyond the measured ones (the first ones may pass before the probe is
#: matched with the ILC's reference publisher: those trials are not counted).
WARMUP_TRIALS = 3


def _arrival(info: dict) -> float:
    """When the middleware received the message (its received_timestamp, system clock, s): not when
    the probe's executor got round to the callback, which on a busy machine can be after both the
    record and the next reference had arrived (then the pair's latency would read near 0)."""
    ns = int(info.get("received_timestamp") or 0)
    return ns * 1e-9 if ns else time.time()


def _pairs(t_rec: dict[int, float], t_ref: dict[int, float]) -> list[int]:
    """Trials j whose record and the reference for j+1 the probe both saw, that reference before
    the record of j+1 (a reference delivered late -- the last one, latched, at the probe's
    matching -- is no loop latency)."""
    return [j for j in sorted(t_rec) if j + 1 in t_ref and (j + 1 not in t_rec or t_ref[j + 1] <= t_rec[j + 1])]


def measure(p: int = 100, trials: int = 20, solver: str = "auto", timeout_s: float = 120.0,
            formulation: str = "auto", trajectory: str = "", children: Children | None = None, joints: int = 1,
            model_update: str = "") -> dict:
    """Run the loop for ``trials`` trials of p samples; returns a results.json record.

    The two nodes are started through ``children`` (tools/procs.py; a fresh one if None) and
    stopped before this returns, also when the benchmark is stopped by SIGINT or SIGTERM.

    For p != 100 the ILC gets a model file with that p (the reference loop otherwise);
    ``formulation`` auto means condensed for p <= 2000 and sparse above (settings.py);
    ``trajectory`` '' means the ILC's default (optimal_rotation), min_jerk above p = 2000
    (optimal_rotation's design is dense in p). ``joints`` 2: the two-link arm of issue 16
    (sim_plant's two_link.yaml and the ILC's two-link.yaml, p = 100 only): each update
    re-linearises the arm along the new reference (ilc_qp_ros/arm.py), or, with ``model_update``
    once, keeps the model linearised along the desired trajectory.
    """
    from ilc_qp_ros.settings import CONDENSED_MAX_P

    form = formulation if formulation != "auto" else ("condensed" if p <= CONDENSED_MAX_P else "sparse")
    kind = trajectory or ("optimal_rotation" if p <= CONDENSED_MAX_P else "min_jerk")
    if joints != 1 and (joints != 2 or p != 100):
        raise ValueError("the several-joint loop is the two-link scenario: joints = 2, p = 100")
    kind = "file" if joints == 2 else kind
    # a domain of its own, so that a demo running beside it is not observed: ILC_BENCH_DOMAIN_ID
    # when set (the tests pass theirs), else a random one
    domain = int(os.environ.get("ILC_BENCH_DOMAIN_ID") or random.randint(120, 220))
    env = _env(domain)
    os.environ.update({k: env[k] for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID")})
    os.environ.pop("ROS_LOCALHOST_ONLY", None)
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import Float64MultiArray

    from ilc_qp_ros_msgs_py import (
        DIAGNOSTICS_TOPIC,
        REFERENCE_TOPIC,
        TRIAL_RECORD_TOPIC,
        ContractError,
        decode_reference,
        decode_trial_record,
        diagnostics_qos,
        reference_qos,
        trial_record_qos,
    )

    rec: dict = {"backend": f"ros-loop({solver})", "formulation": form, "p": p, "joints": joints, "trajectory": kind,
                 "what": "trial record j arrives -> reference j+1 arrives (observer node, same host)",
                 "median_ms": None, "p90_ms": None, "peak_mb": None, "kkt_residual": None, "max_violation": None}
    t_rec: dict[int, float] = {}
    t_ref: dict[int, float] = {}
    logs = Path(tempfile.mkdtemp(prefix="ilc_latency_"))
    ilc_args = ["-p", f"formulation:={form}", "-p", f"trajectory.kind:={kind}"]
    plant_args: list[str] = []
    ilc_file: list[str] = []  # a params file goes first: what -p sets after it wins
    if joints == 2:  # the scenario's files, with absolute paths for the model and the desired move
        plant_args = ["--params-file", str(ROOT / "sim_plant" / "config" / "two_link.yaml")]
        ilc_file = ["--params-file", str(ROOT / "ilc_qp_ros" / "config" / "two-link.yaml")]
        ilc_args += ["-p", f"model_file:={ROOT / 'sim_plant' / 'config' / 'two_link.yaml'}",
                    "-p", f"trajectory.file:={ROOT / 'ilc_qp_ros' / 'config' / 'two_link_move.csv'}"]
        if model_update:
            ilc_args += ["-p", f"model_update:={model_update}"]
            rec["model_update"] = model_update
    elif p != 100:
        (logs / "model.yaml").write_text(f"p: {p}\n")
        ilc_args += ["-p", f"model_file:={logs / 'model.yaml'}"]
    own = children is None
    kids = Children() if own else children
    procs = []
    with rclpy.Context() as ctx:
        node = rclpy.create_node("latency_probe", context=ctx)

        def first_seen(index_of, seen: dict[int, float]):
            """A callback noting when a message of each index (``index_of(msg)``) first came."""
            def on_message(msg: Float64MultiArray, info: dict) -> None:
                t = _arrival(info)
                try:
                    seen.setdefault(index_of(msg), t)
                except ContractError:
                    pass
            return on_message

        sub_rec = node.create_subscription(Float64MultiArray, TRIAL_RECORD_TOPIC, first_seen(
            lambda m: decode_trial_record(m).reference_index, t_rec), trial_record_qos())
        sub_ref = node.create_subscription(Float64MultiArray, REFERENCE_TOPIC, first_seen(
            lambda m: decode_reference(m).trial_index, t_ref), reference_qos())
        # the ILC starts its first trial only once this subscription is matched (wait_for_observers
        # below): at full speed its trials can otherwise all pass before the probe has matched the
        # reference publisher, and the run has no pair to measure
        sub_diag = node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, lambda _m: None, diagnostics_qos())
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        cmds = {
            "sim_plant_node": [sys.executable, str(ROOT / "sim_plant" / "scripts" / "sim_plant_node"),
                               "--ros-args", *plant_args, "-p", "real_time_factor:=0.0", "-p", f"p:={p}"],
            "ilc_node": [sys.executable, str(ROOT / "ilc_qp_ros" / "scripts" / "ilc_node"), "--ros-args", *ilc_file,
                         "-p", f"max_trials:={trials + 1 + WARMUP_TRIALS}", "-p", f"solver:={solver}",
                         "-p", "wait_for_observers:=1", *ilc_args],
        }
        try:
            # the plant first, and the ILC (whose first reference starts the trials) only once the
            # probe is matched with the plant's record publisher: at full speed a trial of p = 100
            # takes ~60 ms, and a probe discovered late (a busy machine) saw none of them
            for name, sub in (("sim_plant_node", sub_rec), ("ilc_node", sub_ref)):
                procs.append(kids.start(name, cmds[name], logs / f"{name}.log", env=env))
                t_match = time.monotonic()
                while sub.get_publisher_count() < 1 and time.monotonic() - t_match < 60.0 \
                        and procs[-1].poll() is None:
                    ex.spin_once(timeout_sec=0.05)
            start = time.monotonic()
            while time.monotonic() - start < timeout_s:
                ex.spin_once(timeout_sec=0.05)
                done = _pairs(t_rec, t_ref)
                if len(done) >= trials:
                    break
                if any(pr.poll() is not None for pr in procs):
                    break
        finally:
            for pr in procs:   # SIGINT, then SIGTERM, then SIGKILL, each after a grace period
                kids.stop(pr)
            kids.items = [(n, pr) for n, pr in kids.items if pr not in procs]
            ex.shutdown()
            node.destroy_subscription(sub_diag)
            node.destroy_node()
    lat = np.array([t_ref[j + 1] - t_rec[j] for j in _pairs(t_rec, t_ref)]) * 1e3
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


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    with Children() as children:
        print(measure(int(argv[0]) if argv else 100, trials=int(argv[1]) if len(argv) > 1 else 20,
                      joints=int(argv[2]) if len(argv) > 2 else 1, children=children))
    return 0


if __name__ == "__main__":
    sys.exit(guarded(main))
