"""Many robots in one ROS graph: the loop topics are relative, so ``__ns`` moves a robot's whole loop.

Three plant/ILC pairs with different configurations run at once in one domain, as processes
started the way ``ros2 run`` starts them (``<prefix>/lib/<pkg>/<exe>``): robot 1 the feasible
scenario, robot 2 a heavier, stiffer robot (its own model file) on a gentler trajectory,
robot 3 the contraction-mapping law, its plant started in the root namespace and put into
``/robot3`` by remapping its three topics (remapping still works). Each must learn exactly as
it does alone (the same error sequence, to the last bit, as an in-process run of that pair
by itself), and each ILC's learned trials must be its own plant's: every diagnostics row of
a namespace (its ``namespace`` key) agrees with the trial record of that namespace's plant
(the RMS error recomputed from the record and that namespace's desired trajectory). One
recorder records all three loops (``namespaces``), another only robot 2's (``__ns``).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from ament_index_python.packages import get_package_prefix
from diagnostic_msgs.msg import DiagnosticArray

from ilc_qp_ros.bag import BagError
from ilc_qp_ros.report import read_bag
from ilc_qp_ros_msgs_py import DIAGNOSTIC_NAME, DIAGNOSTICS_TOPIC, decode_diagnostics, diagnostics_qos, qualified

import ros_helpers
from harness import file_values, learned_alone

REPO = ros_helpers.REPO
TRIALS = 12
NAMESPACES = ("/robot1", "/robot2", "/robot3")


def _exe(pkg: str, exe: str) -> list[str]:
    return [sys.executable, str(Path(get_package_prefix(pkg)) / "lib" / pkg / exe)]


def _yaml(path: str) -> dict:
    return file_values(REPO / path)


def _robots(tmp_path: Path) -> dict[str, dict]:
    model = tmp_path / "heavy.yaml"
    model.write_text(yaml.safe_dump({"sim_plant": {"ros__parameters": {"I": 12.0, "Kp": 1200.0}}}))
    common = {"max_trials": TRIALS, "start_delay": 0.0}
    return {
        "/robot1": {"ilc_file": "ilc_qp_ros/config/feasible.yaml", "ilc": dict(common), "plant": {}},
        "/robot2": {"ilc_file": "ilc_qp_ros/config/feasible.yaml", "plant": {"I": 12.0, "Kp": 1200.0},
                    "ilc": {**common, "model_file": str(model), "trajectory.peak_torque": 100.0}},
        "/robot3": {"ilc_file": "ilc_qp_ros/config/contraction.yaml", "ilc": dict(common), "plant": {}},
    }


def _solo(robot: dict) -> list[float]:
    """The pair alone, in-process, in the root namespace: the error sequence it learns."""
    return learned_alone({**_yaml(robot["ilc_file"]), **robot["ilc"]},
                         {**_yaml("sim_plant/config/default.yaml"), **robot["plant"]},
                         lambda ilc: len(ilc.supervisor.history) >= TRIALS, "solo run")


def _p(values: dict) -> list[str]:
    return [x for k, v in values.items() for x in ("-p", f"{k}:={v}")]


def test_three_robots_in_one_graph_each_learn_as_alone_from_their_own_plant(ros_context, processes, tmp_path):
    import rclpy

    robots = _robots(tmp_path)
    alone = {ns: _solo(robot) for ns, robot in robots.items()}
    assert len({tuple(v) for v in alone.values()}) == 3  # three different configurations, three different runs

    observer = ros_helpers.track(ros_context, rclpy.create_node("ns_observer", context=ros_context))
    rows: dict[str, dict[int, object]] = {ns: {} for ns in NAMESPACES}

    def on_diag(msg):
        if any(s.name == DIAGNOSTIC_NAME for s in msg.status):
            d = decode_diagnostics(msg)
            rows.setdefault(d.extra["namespace"], {})[d.trial] = d

    observer.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, on_diag, diagnostics_qos(1000))
    ex = ros_helpers.make_executor(ros_context, [observer])
    all_bag, robot2_bag = tmp_path / "all", tmp_path / "robot2"
    # the recorders first; each ILC waits for them and the observer on /diagnostics (3), each plant for
    # the recorders on its joint states (robot 2's has both)
    processes.start("rec_all", _exe("ilc_qp_ros", "trial_recorder") + [
        "--output", str(all_bag), "--ros-args", "-p", f"namespaces:=[{', '.join(NAMESPACES)}]"])
    processes.start("rec_robot2", _exe("ilc_qp_ros", "trial_recorder") + [
        "--output", str(robot2_bag), "--ros-args", "-r", "__ns:=/robot2"])
    plant_yaml = str(REPO / "sim_plant" / "config" / "default.yaml")
    remap3 = [x for t in ("ilc/reference", "joint_states", "sim_plant/trial") for x in ("-r", f"{t}:=/robot3/{t}")]
    for ns, robot in robots.items():
        where = ["-r", "__node:=plant3"] + remap3 if ns == "/robot3" else ["-r", f"__ns:={ns}"]
        processes.start(f"plant{ns[-1]}", _exe("sim_plant", "sim_plant_node") + [
            "--ros-args", "--params-file", plant_yaml, *where,
            *_p({**robot["plant"], "wait_for_observers": 2 if ns == "/robot2" else 1})])
        processes.start(f"ilc{ns[-1]}", _exe("ilc_qp_ros", "ilc_node") + [
            "--ros-args", "--params-file", str(REPO / robot["ilc_file"]), "-r", f"__ns:={ns}",
            *_p({**robot["ilc"], "wait_for_observers": 3})])
    try:
        dead = lambda: [n for n, p, _ in processes.items if p.poll() is not None]  # noqa: E731
        res = ros_helpers.spin_until(ex, lambda: all(len(rows[ns]) >= TRIALS for ns in NAMESPACES) or bool(dead()),
                                     180.0, "three loops learned")
        assert res and not dead(), (f"{res}: rows {[(ns, len(r)) for ns, r in rows.items()]}; exited: "
                                    + "; ".join(f"{n}: {processes.log(n)[-800:]}" for n in dead()))
    finally:
        ex.shutdown()
    for name, records in (("rec_all", 3 * TRIALS), ("rec_robot2", TRIALS)):  # the recorders have every record
        ros_helpers.wait_for(
            lambda records=records, name=name: f"trial record {records} written" in processes.log(name), 20.0)
        time.sleep(0.5)  # the last trial's diagnostics follow its record
        assert ros_helpers.stop_process(next(p for n, p, _ in processes.items if n == name)) == 0, processes.log(name)
    together = {ns: [rows[ns][j].rms_error for j in range(TRIALS)] for ns in NAMESPACES}
    for ns in NAMESPACES:
        print(f"\n{ns}: alone {['%.4g' % e for e in alone[ns]]}\n{' ' * len(ns)}  together "
              f"{['%.4g' % e for e in together[ns]]}")
        assert together[ns] == alone[ns], ns  # exactly the same learning
    for i in "123":
        log = processes.log(f"ilc{i}")
        assert "refused trial record" not in log, log[-3000:]

    # one bag of the three loops: each namespace's diagnostics agree with that namespace's records
    with pytest.raises(BagError, match="holds the loops of /robot1, /robot2, /robot3"):
        read_bag(all_bag)
    for ns in NAMESPACES:
        contents = read_bag(all_bag, namespace=ns)
        assert [t.index for t in contents.trials][:TRIALS] == list(range(TRIALS)), ns
        for t in contents.trials[:TRIALS]:
            y = t.position[1:, 0]
            recomputed = float(np.sqrt(np.mean((contents.desired[:, 0] - y) ** 2)))
            assert t.diagnostics is not None and t.diagnostics.extra["namespace"] == ns
            assert recomputed == pytest.approx(t.diagnostics.rms_error_all, rel=1e-12), (ns, t.index)
    topics = set(read_bag(all_bag, namespace="/robot1").message_counts)
    assert {qualified(t, ns) for ns in NAMESPACES for t in ("ilc/reference", "ilc/desired", "joint_states",
                                                             "sim_plant/trial")} | {"/diagnostics"} == topics
    # the recorder in /robot2 recorded robot 2's loop only
    only2 = read_bag(robot2_bag)
    assert only2.namespace == "/robot2" and len(only2.trials) >= TRIALS
    assert {t for t in only2.message_counts if t != "/diagnostics"} == {
        "/robot2/ilc/reference", "/robot2/ilc/desired", "/robot2/joint_states", "/robot2/sim_plant/trial"}
    assert [t.diagnostics.rms_error for t in only2.trials[:TRIALS]] == alone["/robot2"]
