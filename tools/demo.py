#!/usr/bin/env python3
"""The main job: the plant and the ILC node learn a scenario, recorded to MCAP, with figures.

    make demo [SCENARIO=feasible|...|two-link] [PLANT_PARAMS=plant.yaml] [ILC_PARAMS=ilc.yaml]
                                       (runs this with the project's ROS environment)

Starts ``trial_recorder``, ``sim_plant_node`` and ``ilc_node`` as three processes, exactly
as ``ros2 run PKG EXE --ros-args --params-file FILE`` would (the executables under
``<prefix>/lib/<pkg>/``), prints one table row per trial from the ILC's diagnostics,
stops everything cleanly after the last trial and turns the bag into a report:
``bags/<scenario>/<scenario>.mcap`` and ``bags/<scenario>/report/``.

``SCENARIO=streaming`` runs the feasible scenario on a streaming robot instead: the plant in
``mode: streaming`` (``sim_plant/config/streaming.yaml``: per-sample commands, state kept,
simulated time on ``/clock`` in lockstep), ``trial_runner`` between it and the ILC (homing,
limit checks, records from ``joint_states``), every node but the recorder on the simulated
time (``use_sim_time`` in their parameter files). It also prints what the plant's streaming
status and the runner's per-trial statuses said (clamped periods, records not published).
``SCENARIO=identified`` runs a plant off the ILC's model in five parameters
(``sim_plant/config/identified.yaml``) with ``model_source: identified``: the ILC identifies
the loop from its own trials (probing trials first, marked in the report).

``SCENARIO=two-link`` runs the two-link arm of issue 16 (sim_plant's ``two_link.yaml``, the ILC's
``two-link.yaml``): both joints learnt at once on the coupled loop linearised along each trial's
reference, 12 trials by default; the table gets each joint's kept-sample error, torque peak and
clamped samples.

Parameter files: the scenario's (``ilc_qp_ros/config/<scenario>.yaml`` and sim_plant's
``<scenario>.yaml`` (``two_link.yaml`` for two-link), or its ``default.yaml`` when it has none)
unless ``--ilc-params`` / ``--plant-params`` name others (either, both or neither); the outputs are named after the
scenario all the same. Both files are checked before any process starts, as the nodes would
check them (the ILC's through its whole design, model file included), and the ILC's model
must have the plant's samples per trial: a bad file ends the driver with one line naming the
file and the parameter, exit status 2.

Nothing is left to timing: the ILC holds its first reference until this driver's monitor
and the recorder are matched on ``/diagnostics`` (``wait_for_observers``), and the plant its
first trial until the recorder is matched on ``/joint_states``; the monitor and the recorder
keep deep queues, so they get every per-trial message at any speed of the loop. At the end
the bag is counted: every trial's record, diagnostics and p + 1 joint states must be in it.
Stopped by SIGINT or SIGTERM, the driver stops its three processes and exits with status 130
or 143; nothing is left running.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from procs import Children, guarded, ros_defaults  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SCENARIOS = ("feasible", "feasible-unconstrained", "infeasible", "contraction", "isometry", "streaming",
             "identified", "two-link")
#: A scenario's plant file (sim_plant's config folder) where it is not ``<scenario>.yaml``.
PLANT_FILES = {"two-link": "two_link.yaml"}
#: Trials run by default: 15, or the scenario's own number.
TRIALS = {"two-link": 12}

ros_defaults()


def executable(pkg: str, exe: str) -> list[str]:
    """The command ``ros2 run pkg exe`` would start."""
    from ament_index_python.packages import get_package_prefix

    path = Path(get_package_prefix(pkg)) / "lib" / pkg / exe
    if not os.access(path, os.X_OK):
        raise SystemExit(f"{path} is missing or not executable: run 'make venv' first")
    return [sys.executable, str(path)]


def config(pkg: str, name: str, default: str | None = None) -> str:
    """The installed parameter file ``name`` of ``pkg`` (or its ``default`` file when there is none)."""
    from ament_index_python.packages import get_package_share_directory

    path = Path(get_package_share_directory(pkg)) / "config" / name
    if not path.is_file() and default is not None:
        path = path.with_name(default)
    if not path.is_file():
        raise SystemExit(f"no parameter file {path}")
    return str(path)


class ParamsFileError(Exception):
    """A parameter file the nodes would refuse: the message names the file and the parameter."""


def node_parameters(path: str, node: str, what: str) -> dict:
    """The ``ros__parameters`` a params file gives node ``node`` (entries ``/**``, ``/**/node``, then ``node``, merged).

    Raises ParamsFileError naming the file (and the key) when the file is missing, is not
    YAML, is not in the params-file form ``<node>: {ros__parameters: {...}}``, or gives the
    node nothing (ROS would start it with the defaults, silently).
    """
    import yaml

    file = Path(path)
    if not file.is_file():
        raise ParamsFileError(f"{what} parameter file {path}: no such file")
    try:
        doc = yaml.safe_load(file.read_text())
    except yaml.YAMLError as exc:
        raise ParamsFileError(f"{what} parameter file {path}: not valid YAML: {exc}".replace("\n", " ")) from None
    if not isinstance(doc, dict) or not doc:
        raise ParamsFileError(f"{what} parameter file {path}: expected '{node}: {{ros__parameters: {{...}}}}', "
                              f"got {type(doc).__name__ if not isinstance(doc, dict) else 'an empty mapping'}")
    values: dict = {}
    found = False
    for key in ("/**", f"/**/{node}", node, f"/{node}"):
        if key not in doc:
            continue
        body = doc[key]
        if not isinstance(body, dict) or not isinstance(body.get("ros__parameters"), dict):
            raise ParamsFileError(f"{what} parameter file {path}: parameter '{key}.ros__parameters': "
                                  "must be a mapping of parameters")
        values.update(body["ros__parameters"])
        found = True
    if not found:
        raise ParamsFileError(f"{what} parameter file {path}: no 'ros__parameters' for node '{node}' "
                              f"(top-level keys: {', '.join(map(str, doc))}); ROS would start the node "
                              "with its defaults")
    from ilc_qp_ros_msgs_py.fields import flatten, is_ros_own_parameter

    # rclpy's own parameters (use_sim_time, ...) are the node's business, not its settings'
    own = {k.split(".")[0] for k in flatten(values) if is_ros_own_parameter(k)}
    return {k: v for k, v in values.items() if k not in own}


def check_params_files(ilc_yaml: str, plant_yaml: str) -> tuple[int, str]:
    """Check both parameter files as the nodes would; returns (the plant's samples per trial p + 1,
    the ILC's model_file)."""
    from ilc_qp_ros.design import build_design
    from ilc_qp_ros.node import share_config_dirs
    from ilc_qp_ros.settings import IlcSettings, SettingsError
    from ilc_qp_ros_msgs_py import ILC_NODE_NAME, PLANT_NODE_NAME
    from sim_plant.arm import ArmParams, params_from_dict
    from sim_plant.params import ParameterError

    plant_values = node_parameters(plant_yaml, PLANT_NODE_NAME, "plant")
    try:
        plant = params_from_dict(plant_values)
    except ParameterError as exc:
        raise ParamsFileError(f"plant parameter file {plant_yaml}: {exc}") from None
    ilc_values = node_parameters(ilc_yaml, ILC_NODE_NAME, "ILC")
    try:
        settings = IlcSettings.from_mapping(ilc_values)
        design = build_design(settings, search=share_config_dirs())
    except SettingsError as exc:
        raise ParamsFileError(f"ILC parameter file {ilc_yaml}: {exc}") from None
    except ValueError as exc:  # a law or model error that names no parameter
        raise ParamsFileError(f"ILC parameter file {ilc_yaml}: the design cannot be built: {exc}") from None
    if design.p != plant.p:
        raise ParamsFileError(f"ILC parameter file {ilc_yaml}: parameter 'model_file': the ILC's model has "
                              f"p = {design.p} samples per trial, the plant (file {plant_yaml}) p = {plant.p}; "
                              "the ILC would refuse every trial record")
    joints = plant.links if isinstance(plant, ArmParams) else 1
    if design.joints != joints:
        raise ParamsFileError(f"ILC parameter file {ilc_yaml}: parameter 'model_file': the ILC's model has "
                              f"{design.joints} joint(s), the plant (file {plant_yaml}) {joints}; the ILC would refuse "
                              "every trial record")
    return plant.p + 1, settings.model_file


def params_files(scenario: str, plant_params: str | None, ilc_params: str | None) -> tuple[str, str, int]:
    """(ILC file, plant file, samples per trial): the given files or the scenario's, checked
    (``check_params_files``; raises ParamsFileError). Prints a note when only the plant file is
    given and the ILC's model is still the reference scenario's."""
    ilc_yaml = str(Path(ilc_params).resolve()) if ilc_params else config("ilc_qp_ros", f"{scenario}.yaml")
    plant_yaml = (str(Path(plant_params).resolve()) if plant_params
                  else config("sim_plant", PLANT_FILES.get(scenario, f"{scenario}.yaml"),
                              default="default.yaml"))  # a scenario's own plant
    samples, model_file = check_params_files(ilc_yaml, plant_yaml)
    if plant_params and not model_file:
        print(f"note: the ILC's model_file is '' (the reference scenario's model), the plant runs {plant_yaml}; "
              "set model_file in the ILC file to model that plant")
    return ilc_yaml, plant_yaml, samples


class Monitor:
    """Subscribes to the ILC diagnostics and prints one row per trial."""

    HEADER = (
        f"{'trial':>5} {'rms kept [rad]':>14} {'rms all [rad]':>14} {'max|u| [Nm]':>11} "
        f"{'max|u_dem|':>10} {'sat':>4} {'qp status':>14} {'qp ms':>7}"
    )

    def __init__(self, context):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray

        from ilc_qp_ros_msgs_py import DIAGNOSTICS_TOPIC, diagnostics_qos, lossless

        self.node = rclpy.create_node("demo_monitor", context=context)
        self.rows: dict[int, object] = {}
        self.stopped_message = ""
        self.statuses: dict[str, list[dict[str, str]]] = {}  # the other statuses' values, by name
        self.node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, self._on_diag,
                                      lossless(diagnostics_qos()))

    def _on_diag(self, msg) -> None:
        from ilc_qp_ros_msgs_py import DIAGNOSTIC_NAME, ContractError, decode_diagnostics

        for status in msg.status:
            if status.name != DIAGNOSTIC_NAME:
                self.statuses.setdefault(status.name, []).append(
                    {"message": status.message, **{kv.key: kv.value for kv in status.values}})
        try:
            d = decode_diagnostics(msg)
        except ContractError:
            return
        if d.trial in self.rows:
            return
        self.rows[d.trial] = d
        # a robot's record carries no demanded torque (NaN) and no saturation flags (-1): unknown
        sat = "-" if d.saturated_samples < 0 else d.saturated_samples
        demand = "-" if d.max_abs_torque_demand != d.max_abs_torque_demand else f"{d.max_abs_torque_demand:.2f}"
        print(
            f"{d.trial:>5} {d.rms_error:>14.3e} {d.rms_error_all:>14.3e} {d.max_abs_torque:>11.2f} "
            f"{demand:>10} {sat:>4} {d.qp_status:>14} {d.qp_solve_ms:>7.2f}",
            flush=True,
        )
        joints = d.extra.get("joint_names", "").split(",")
        if len(joints) > 1:  # an arm: each joint's kept error, torque peak (of the record) and clamped samples
            import json

            rms, peak, sat = (json.loads(d.extra.get(k, "[]")) for k in
                              ("rms_error_per_joint", "max_abs_torque_per_joint", "saturated_samples_per_joint"))
            print("      " + "; ".join(f"{name}: rms kept {e:.3e}, max|u| {u:.4f} N m, {c} clamped"
                                       for name, e, u, c in zip(joints, rms, peak, sat, strict=False)), flush=True)
        if d.extra.get("learning") == "stopped":
            self.stopped_message = d.message


def count_bag(bag: Path) -> dict[str, int]:
    """Messages per topic in a finished bag (its summary)."""
    from mcap.reader import make_reader

    with open(bag, "rb") as f:
        summary = make_reader(f).get_summary()
    if summary is None or summary.statistics is None:
        return {}
    topics = {cid: ch.topic for cid, ch in summary.channels.items()}
    out: dict[str, int] = {}
    for cid, n in summary.statistics.channel_message_counts.items():
        out[topics[cid]] = out.get(topics[cid], 0) + n
    return out


def valid_counts(bag: Path) -> dict[str, int]:
    """Messages per topic that follow the topic contract (a flood's garbage, recorded too, not counted)."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    import ilc_qp_ros_msgs_py as c
    from ilc_qp_ros.bag.reader import BagReader

    decoders = {c.qualified(c.TRIAL_RECORD_TOPIC): (Float64MultiArray, c.decode_trial_record),
                c.qualified(c.JOINT_STATES_TOPIC): (JointState, c.decode_joint_state),
                c.DIAGNOSTICS_TOPIC: (DiagnosticArray, c.decode_diagnostics)}
    out: dict[str, int] = {}
    for item in BagReader(bag):
        topic = item.channel.topic
        if topic not in decoders:
            continue
        cls, decode = decoders[topic]
        try:
            msg = deserialize_message(item.message.data, cls)
            if topic == c.DIAGNOSTICS_TOPIC and msg.status and all(s.name != c.DIAGNOSTIC_NAME for s in msg.status):
                out["other_statuses"] = out.get("other_statuses", 0) + 1  # input, stall: not per-trial
                continue
            decode(msg)
        except Exception:  # noqa: BLE001 - not a message of the contract
            continue
        out[topic] = out.get(topic, 0) + 1
    return out


def check_bag(bag: Path, trials: int, samples: int) -> list[str]:
    """What is missing from the bag of a run of ``trials`` trials of ``samples`` samples (empty: nothing)."""
    import ilc_qp_ros_msgs_py as c

    counts = valid_counts(bag)
    problems = []
    if counts.get(c.qualified(c.TRIAL_RECORD_TOPIC), 0) < trials:
        problems.append(f"{counts.get(c.qualified(c.TRIAL_RECORD_TOPIC), 0)} trial records, expected {trials}")
    if counts.get(c.qualified(c.JOINT_STATES_TOPIC), 0) < trials * samples:
        problems.append(f"{counts.get(c.qualified(c.JOINT_STATES_TOPIC), 0)} joint states, "
                        f"expected {trials} x {samples}")
    if counts.get(c.DIAGNOSTICS_TOPIC, 0) < trials:
        problems.append(f"{counts.get(c.DIAGNOSTICS_TOPIC, 0)} learning diagnostics, expected {trials}")
    return problems


def report_streaming(statuses: dict[str, list[dict[str, str]]]) -> int:
    """Print what the streaming plant and the runner reported; 1 if the runner published no record."""
    plant = statuses.get("sim_plant: streaming", [])
    if plant:
        last = plant[-1]
        print(f"plant: {last['cycles']} sample periods streamed, {last['saturated_cycles']} with the actuator "
              f"clamped (max_excess {float(last['max_excess']):.3g} N m), "
              f"{last['lockstep_timeouts']} lockstep timeout(s)")
    trials = statuses.get("trial_runner: trial", [])
    refused = [t for t in trials if t.get("record") == "refused"]
    if trials:
        jitter = max(float(t.get("period_jitter_max_ms", "nan")) for t in trials)
        lead = min(float(t.get("lead_min_ms", "nan")) for t in trials)
        print(f"runner: {len(trials) - len(refused)} record(s) published, {len(refused)} not published; commands "
              f"at least {lead:.3f} ms ahead of their cycle, period jitter at most {jitter:.3f} ms (simulated time)")
    for t in refused:
        print(f"runner: {t['message']}")
    return 0 if trials and len(refused) < len(trials) else 1


def run(scenario: str, trials: int, timeout_s: float, out_root: Path, plant_params: str | None,
        extra_ilc_args: list[str], ilc_params: str | None = None) -> int:
    import shutil

    import rclpy

    from ilc_qp_ros_msgs_py import JOINT_STATES_TOPIC, qualified

    try:
        ilc_yaml, plant_yaml, samples = params_files(scenario, plant_params, ilc_params)
    except ParamsFileError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = out_root / scenario
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    logs = out / "logs"
    logs.mkdir()
    streaming = scenario == "streaming"
    commands = {
        "trial_recorder": executable("ilc_qp_ros", "trial_recorder") + ["--output", str(out)],
        # trial mode: the first trial waits for the recorder on joint_states; streaming: the robot runs
        # all along, and the ILC's first reference waits for the recorder on /diagnostics
        "sim_plant_node": executable("sim_plant", "sim_plant_node")
        + ["--ros-args", "--params-file", plant_yaml] + ([] if streaming else ["-p", "wait_for_observers:=1"]),
    }
    if streaming:
        commands["trial_runner"] = executable("ilc_qp_ros", "trial_runner") + [
            "--ros-args", "--params-file", config("ilc_qp_ros", "trial_runner.yaml")]
    commands["ilc_node"] = executable("ilc_qp_ros", "ilc_node") + [
        "--ros-args", "--params-file", ilc_yaml, "-p", f"max_trials:={trials}", "-p", "wait_for_observers:=2",
        "-p", "start_delay:=0.0"] + extra_ilc_args
    print(f"scenario {scenario}: {trials} trials; ROS_DOMAIN_ID={os.environ['ROS_DOMAIN_ID']}, "
          f"discovery {os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE']}")
    print(f"  ILC parameters   {ilc_yaml}\n  plant parameters {plant_yaml}\n  logs             {logs}/")
    status = 0
    started = time.monotonic()
    with rclpy.Context() as ctx, Children() as children:
        monitor = Monitor(ctx)
        ex = rclpy.executors.SingleThreadedExecutor(context=ctx)
        ex.add_node(monitor.node)
        try:
            for name, cmd in commands.items():
                children.start(name, cmd, logs / f"{name}.log")
            print(Monitor.HEADER)
            while len(monitor.rows) < trials:
                ex.spin_once(timeout_sec=0.1)
                dead = children.dead()
                if dead:
                    print(f"error: {dead[0][0]} exited with status {dead[0][1]}; see {logs}/{dead[0][0]}.log")
                    status = 1
                    break
                if time.monotonic() - started > timeout_s:
                    print(f"error: only {len(monitor.rows)} of {trials} trials after {timeout_s:.0f} s")
                    status = 1
                    break
            # the recorder has the last trial's messages once the monitor has (both subscribe alike);
            # a moment for the joint states of the last trial, which precede its record, and (streaming)
            # for the runner's last per-trial status, which a busy machine may deliver after the ILC's
            end = time.monotonic() + 0.5
            late = time.monotonic() + 5.0
            while time.monotonic() < end or (streaming and time.monotonic() < late
                                              and len(monitor.statuses.get("trial_runner: trial", [])) < trials):
                ex.spin_once(timeout_sec=0.05)
        finally:
            codes = children.stop_all()
            ex.shutdown()
    elapsed = time.monotonic() - started
    for name, code in codes.items():
        if code != 0:
            print(f"error: {name} exited with status {code}; see {logs}/{name}.log")
            status = 1
    if monitor.stopped_message:
        print(f"ILC: {monitor.stopped_message}")
    if streaming:
        status = max(status, report_streaming(monitor.statuses))
    bag = out / f"{scenario}.mcap"
    if not bag.is_file():
        print(f"error: no bag at {bag}")
        return 1
    problems = check_bag(bag, trials, samples)
    counts, valid = count_bag(bag), valid_counts(bag)
    js = qualified(JOINT_STATES_TOPIC)
    garbage = (sum(counts.get(t, 0) - n for t, n in valid.items() if t != "other_statuses")
               - valid.get("other_statuses", 0))
    print(f"bag: {valid.get(js, 0)} joint states, "
          + ", ".join(f"{valid.get(t, n)} on {t}" for t, n in sorted(counts.items()) if t != js)
          + (f" (and {valid['other_statuses']} other statuses)" if valid.get("other_statuses") else "")
          + (f"; and {garbage} messages that do not follow the topic contract" if garbage else ""))
    for p in problems:
        print(f"error: the bag is incomplete: {p}")
        status = 1
    with Children() as children:
        report = children.run("ilc_report",
                              executable("ilc_qp_ros", "ilc_report") + [str(bag), "--out", str(out / "report")])
    if report.returncode != 0:
        print("error: ilc_report failed")
        return 1
    print(f"bag    {bag}\nreport {out / 'report'}/\n{trials} trials in {elapsed:.1f} s")
    return status


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="feasible", choices=SCENARIOS)
    ap.add_argument("--trials", type=int, default=None, help="trials to run (default 15; two-link 12)")
    ap.add_argument("--timeout", type=float, default=180.0, help="seconds before giving up (default 180)")
    ap.add_argument("--out", type=Path, default=REPO / "bags", help="output root (default bags/)")
    ap.add_argument("--plant-params", default=None, help="plant params file (default the scenario's, "
                                                          "sim_plant/config/<scenario>.yaml, else default.yaml)")
    ap.add_argument("--ilc-params", default=None, help="ILC params file (default the scenario's, "
                                                       "ilc_qp_ros/config/<scenario>.yaml)")
    ap.add_argument("--ilc-arg", action="append", default=[], help="extra -p NAME:=VALUE for ilc_node")
    a = ap.parse_args(argv)
    extra = [x for kv in a.ilc_arg for x in ("-p", kv)]
    trials = a.trials if a.trials is not None else TRIALS.get(a.scenario, 15)
    return run(a.scenario, trials, a.timeout, a.out, a.plant_params, extra, a.ilc_params)


if __name__ == "__main__":
    sys.exit(guarded(main, name="demo"))
