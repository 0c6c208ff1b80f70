"""Every command block of the README's ROS sections works as written.

The README's blocks in the sections ``README_SECTIONS`` are read from the README itself and run
line by line with bash, from a workspace root whose ``src/ilc_qp_ros`` is this repository, each
line a terminal of its own, in the README's order (the recorder first). ``ros2`` there is a
stand-in for ros2cli's ``ros2 run PKG EXE ARGS``, which is not installable from PyPI: it does
what ``ros2 run`` does, executing ``<prefix>/lib/PKG/EXE ARGS`` of the first prefix on
``AMENT_PREFIX_PATH`` whose ament index has PKG, and nothing else (any other ``ros2`` verb
fails). Each block's outcome is checked: the loop learns its 15 trials and stops learning, every
process stops on Ctrl-C (SIGINT) with status 0, ``trial_recorder --output FILE`` wrote FILE with
every trial, the report is written. A block this test does not know fails it, so no command in
those sections goes untested:

- the two-machine block runs in ``test_two_hosts.py`` (two network namespaces);
- the workspace set-up block (``git clone``, ``rosdep install``, ``colcon build``) needs a ROS 2
  install and the network: its pip line runs offline (``--dry-run`` against the environment),
  and every run dependency of ``requirements.txt`` must be declared in a ``package.xml`` with its
  rosdep key or be listed in ``requirements-workspace.txt``.

Also here: a recorder started during a run records from the next trial on; the parameters fixed
at start-up are ``read_only`` in the descriptors every node serves over ROS (what ``ros2 param
describe`` shows); no file of the repository refers to a file outside it.
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from itertools import pairwise
from pathlib import Path

import pytest
from rclpy.parameter import Parameter

from ilc_qp_ros.report import read_bag

import ros_helpers
from readme import make_workspace, readme_blocks, readme_lines

REPO = ros_helpers.REPO
README_SECTIONS = ("Networking", "Many robots in one graph", "On a robot: trial_runner", "In a ROS 2 workspace")
NODES = ("sim_plant_node", "ilc_node", "trial_recorder", "trial_runner")  # run until Ctrl-C
LEARNED = "learning stopped: trial limit reached (15 trials)"
T_TRIAL = 1.0 / 8.0  # s: one trial of the reference scenario (1 s) at real_time_factor 8


@pytest.fixture
def workspace(tmp_path):
    """A workspace root: src/ilc_qp_ros is this repository; `ros2` on PATH is the stand-in."""
    return make_workspace(tmp_path)


class Terminals:
    """One bash per README line, in the workspace root, each in its own session (a terminal)."""

    def __init__(self, ws: Path, env: dict[str, str], logs: Path) -> None:
        self.ws, self.env, self.logs = ws, env, logs
        self.items: list[tuple[str, subprocess.Popen, Path]] = []

    def start(self, line: str) -> None:
        log = self.logs / f"terminal{len(self.items)}.log"
        with open(log, "wb") as out:
            proc = subprocess.Popen(["bash", "-c", line], cwd=self.ws, env=self.env, stdout=out,
                                    stderr=subprocess.STDOUT, start_new_session=True)
        self.items.append((line, proc, log))

    def log(self, i: int) -> str:
        return self.items[i][2].read_text(errors="replace")

    def wait_for(self, i: int, text: str, timeout: float) -> None:
        ok = ros_helpers.wait_for(lambda: text in self.log(i) or any(p.poll() is not None for _, p, _ in self.items),
                                  timeout)
        dead = [(line, p.returncode) for line, p, _ in self.items if p.poll() is not None]
        assert ok and not dead and text in self.log(i), (
            f"waiting for {text!r} from {self.items[i][0]!r}; exited: {dead}\n"
            + "\n".join(f"--- {line}\n{self.log(k)[-1500:]}" for k, (line, _, _) in enumerate(self.items)))

    def ctrl_c_all(self) -> None:
        """Ctrl-C in every terminal, last started first; each must stop with status 0 and say so."""
        for k in reversed(range(len(self.items))):
            line, proc, _ = self.items[k]
            assert ros_helpers.stop_process(proc, signal.SIGINT, timeout_s=20.0) == 0, (line, self.log(k)[-2000:])
            assert "stopped (SIGINT)" in self.log(k) and "Traceback" not in self.log(k), (line, self.log(k)[-2000:])

    def kill_all(self) -> None:
        for _, proc, _ in self.items:
            ros_helpers.stop_process(proc, signal.SIGKILL)


def _runs_here(lines: list[str]) -> bool:
    """A block of nodes to run on this host (the SUBNET one runs only inside two network namespaces)."""
    return all(any(f" {exe}" in line for exe in NODES) and "SUBNET" not in line for line in lines)


def _index(lines, exe):
    return next(i for i, line in enumerate(lines) if f" {exe}" in line)


def _check_loop_bag(path: Path, namespace: str = "/", measured_only: bool = False) -> list[float]:
    contents = read_bag(path)
    assert contents.complete and contents.namespace == namespace
    assert [t.index for t in contents.trials] == list(range(15))
    no_diagnostics = [t.index for t in contents.trials if t.diagnostics is None]
    assert not no_diagnostics, (path, no_diagnostics, contents.message_counts)
    assert all((t.demanded is None) == measured_only for t in contents.trials)
    assert contents.message_counts[f"{namespace.rstrip('/')}/joint_states"] >= 15 * 101
    rms = [t.diagnostics.rms_error for t in contents.trials]
    assert rms[11] <= 1e-3 * rms[0]
    return rms


def _check_setup_block(lines: list[str]) -> None:
    assert any(line.startswith("cd ~/ws/src && git clone") for line in lines)
    assert any("rosdep install --from-paths src --ignore-src" in line for line in lines)
    assert any(line.startswith("colcon build") for line in lines)
    pip = next(line for line in lines if "pip install" in line)
    files = re.findall(r"src/ilc_qp_ros/(\S+)", pip)
    assert files == ["requirements-workspace.txt", "requirements-lock.txt"], pip
    # the pip line, offline, against this environment: every name there is pinned and installed
    out = subprocess.run([sys.executable, "-m", "pip", "install", "--dry-run", "--no-index", "--no-deps",
                          "-r", str(REPO / files[0]), "-c", str(REPO / files[1])],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "Would install" not in out.stdout, out.stdout + out.stderr
    # every run dependency of requirements.txt: a rosdep key in a package.xml, or pip in the workspace
    keys = {"numpy": "python3-numpy", "scipy": "python3-scipy", "pyyaml": "python3-yaml",
            "matplotlib": "python3-matplotlib", "rosbags": "python3-rosbags-pip"}  # rosdistro's rosdep/python.yaml
    declared = set()
    for pkg in ("ilc_qp_ros_msgs_py", "sim_plant", "ilc_qp_ros"):
        declared |= {e.text for e in ET.parse(REPO / pkg / "package.xml").getroot().iter("exec_depend")}
    pip_only = {ln.strip().lower() for ln in (REPO / files[0]).read_text().splitlines()
                if ln.strip() and not ln.startswith("#")}
    required = {ln.split("==")[0].strip().lower() for ln in (REPO / "requirements.txt").read_text().splitlines()
                if "==" in ln and not ln.startswith("#") and not ln.startswith("ros-jazzy-")}
    for name in sorted(required):
        assert keys.get(name) in declared or name in pip_only, f"{name}: no rosdep key declared, not in {files[0]}"
    assert not pip_only & set(keys), "a package with a rosdep key is pip-installed too"
    for msgs in ("std_msgs", "sensor_msgs", "diagnostic_msgs", "trajectory_msgs", "rosgraph_msgs", "rclpy"):
        assert msgs in declared, msgs


def test_every_command_block_of_the_ros_sections_works_as_written(workspace, tmp_path):
    """The blocks that start nodes run at once, each in a ROS domain of its own (as on separate
    machines), to save time; the others after them, in the README's order."""
    ws, env = workspace
    blocks = readme_blocks(README_SECTIONS)
    checked, loops = [], []
    for title, lines in blocks:
        if _runs_here(lines):
            domain = ros_helpers.run_domain(ros_helpers.DOMAIN_OFFSETS["test_readme_commands"] + len(loops))
            terms = Terminals(ws, {**env, "ROS_DOMAIN_ID": str(domain)}, tmp_path / f"block{len(loops)}")
            terms.logs.mkdir()
            loops.append((title, lines, terms, time.monotonic()))
    try:
        for _title, lines, terms, _ in loops:
            for line in lines:
                terms.start(line)
                time.sleep(0.5)  # terminals are opened one after the other
        for title, lines, terms, t0 in loops:
            terms.wait_for(_index(lines, "ilc_node"), LEARNED, 150.0)
            time.sleep(0.5)  # the last trial's messages reach the recorder
            terms.ctrl_c_all()
            out = re.search(r"--output (\S+)", lines[_index(lines, "trial_recorder")]).group(1)
            namespace = re.search(r"__ns:=(\S+)", lines[0]).group(1) if "__ns:=" in lines[0] else "/"
            rms = _check_loop_bag(ws / out, namespace, measured_only=any("trial_runner" in x for x in lines))
            print(f"\n{title}: {len(lines)} terminals, done {time.monotonic() - t0:.1f} s after the first; "
                  f"rms {rms[0]:.4g} -> {rms[11]:.4g} (trial 11)")
            if namespace != "/":
                topics = set(read_bag(ws / out).message_counts)
                assert all(t == "/diagnostics" or t.startswith(namespace + "/") for t in topics), topics
            checked.append(title)
    finally:
        for *_, terms, _ in loops:
            terms.kill_all()
    for title, lines in blocks:
        first = lines[0]
        if _runs_here(lines):
            continue
        if "ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET" in first:
            assert readme_lines() == lines  # run there, on two hosts
        elif "git clone" in first:
            _check_setup_block(lines)
        elif first.startswith("ros2 run ilc_qp_ros ilc_report"):
            for line in lines:
                res = subprocess.run(["bash", "-c", line], cwd=ws, env=env, capture_output=True, text=True,
                                     timeout=120)
                assert res.returncode == 0, (line, res.stdout[-2000:], res.stderr[-2000:])
                folder = ws / re.search(r"--out (\S+)", line).group(1)
                assert (folder / "overview.png").is_file() and len(
                    __import__("json").loads((folder / "summary.json").read_text())) == 15
        else:
            pytest.fail(f"README block in {title!r} that this test does not run: {lines}")
        checked.append(title)
    assert set(checked) == set(README_SECTIONS), checked
    assert len(loops) == 3, [t for t, *_ in loops]


def test_a_recorder_started_during_a_run_records_from_the_next_trial_on(processes, tmp_path):
    """The plant paced to 8x real time (125 ms a trial), 50 trials; the recorder joins after trial 5."""
    from ament_index_python.packages import get_package_prefix

    def exe(pkg, name):
        return [sys.executable, str(Path(get_package_prefix(pkg)) / "lib" / pkg / name)]

    trials = 50
    processes.start("plant", exe("sim_plant", "sim_plant_node") + ["--ros-args", "-p", "real_time_factor:=8.0"])
    processes.start("ilc", exe("ilc_qp_ros", "ilc_node") + ["--ros-args", "-p", f"max_trials:={trials}",
                                                           "-p", "start_delay:=0.0"])
    assert ros_helpers.wait_for(lambda: "trial 5:" in processes.log("ilc"), 60.0), processes.log("ilc")
    rec = processes.start("recorder", exe("ilc_qp_ros", "trial_recorder") + ["--output", str(tmp_path / "late")])
    assert ros_helpers.wait_for(lambda: f"trial {trials - 1}:" in processes.log("ilc"), 90.0), processes.log("ilc")
    time.sleep(0.5)
    assert ros_helpers.stop_process(rec) == 0, processes.log("recorder")
    contents = read_bag(tmp_path / "late")
    indices = [t.index for t in contents.trials]
    assert 5 < indices[0] < trials - 20 and indices == list(range(indices[0], trials)), indices  # joined mid-run
    # whole trials (record, diagnostics, reference) from the one after it had discovered the ILC, to the end
    whole = [t.index for t in contents.trials if t.diagnostics is not None and t.reference is not None]
    first = whole[0]
    assert whole == list(range(first, trials)), whole
    assert (first - indices[0]) * T_TRIAL <= 3.0, (indices[0], first)  # discovery: within 3 s of trials
    # Every joint state from the trial in which the recorder's joint-state subscription matched on: the
    # plant stamps trial j's samples stamp0_j + k T / 8, so a run of stamps 1.25 ms apart is one trial's
    # stream, and every run but the first (the trial it joined during) has all 101 samples. That
    # subscription matches on its own, so it may join during trial ``first`` (seen: 22 of its 101
    # samples) or the one after, not later.
    runs = _stamp_runs(_joint_state_stamps(tmp_path / "late"), round(0.01 / 8 * 1e9))
    assert all(n == 101 for n in runs[1:]) and len(runs) - 1 >= trials - first - 1, (first, runs)
    assert "every recorded topic has a publisher matched" in processes.log("recorder")
    print(f"\nrecorder joined at trial {indices[0]} of {trials}; whole trials from {first} on")


def _joint_state_stamps(bag: Path) -> list[int]:
    """The header stamps of a bag's /joint_states, in the bag's order (read with rosbags)."""
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic == "/joint_states"]
        return [(m := reader.deserialize(raw, c.msgtype)).header.stamp.sec * 10**9 + m.header.stamp.nanosec
                for c, _, raw in reader.messages(connections=conns)]


def _stamp_runs(stamps: list[int], step_ns: int) -> list[int]:
    """Lengths of the runs of consecutive stamps exactly ``step_ns`` apart."""
    runs = [1] if stamps else []
    for a, b in pairwise(stamps):
        if b - a == step_ns:
            runs[-1] += 1
        else:
            runs.append(1)
    return runs


def test_parameters_fixed_at_start_up_are_read_only_over_ros(ros_context, tmp_path):
    """What ``ros2 param describe`` shows: each node's descriptors, served by its parameter services."""
    import rclpy
    from rclpy.parameter_client import AsyncParameterClient

    from ilc_qp_ros.node import IlcNode
    from ilc_qp_ros.recorder import RecorderSettings, TrialRecorder
    from ilc_qp_ros.runner import RunnerSettings, limit_specs
    from ilc_qp_ros.settings import IlcSettings
    from ilc_qp_ros.trial_runner import TrialRunner
    from ilc_qp_ros_msgs_py.fields import specs_of
    from sim_plant.node import SimPlantNode
    from sim_plant.params import param_specs

    nodes = {
        "/ilc": (IlcNode(context=ros_context), IlcSettings.specs()),
        "/sim_plant": (SimPlantNode(context=ros_context), param_specs()),
        "/trial_runner": (TrialRunner(context=ros_context, parameter_overrides=[
            Parameter(k, value=v) for k, v in {"joint_limits.joint1.has_position_limits": True,
                                               "joint_limits.joint1.min_position": -1.0,
                                               "joint_limits.joint1.max_position": 1.0,
                                               "joint_limits.joint1.has_velocity_limits": True,
                                               "joint_limits.joint1.max_velocity": 1.0}.items()]),
                          {**RunnerSettings.specs(), **limit_specs("joint1")}),
        "/trial_recorder": (TrialRecorder(context=ros_context, parameter_overrides=[
            Parameter("output", value=str(tmp_path / "describe.mcap"))]),
                            specs_of(RecorderSettings)),
    }
    for node, _ in nodes.values():
        ros_helpers.track(ros_context, node)
    client_node = ros_helpers.track(ros_context, rclpy.create_node("describer", context=ros_context))
    ex = ros_helpers.make_executor(ros_context, [client_node] + [n for n, _ in nodes.values()])
    try:
        for name, (_node, specs) in nodes.items():
            client = AsyncParameterClient(client_node, name)
            assert ros_helpers.spin_until(ex, client.services_are_ready, 20.0, f"{name} services")
            future = client.describe_parameters(list(specs))
            assert ros_helpers.spin_until(ex, future.done, 20.0, f"describe {name}")
            got = {d.name: d for d in future.result().descriptors}
            for pname, spec in specs.items():
                assert got[pname].read_only == spec.read_only, (name, pname)
                assert got[pname].description.startswith(spec.description[:40]), (name, pname)
            fixed = next(p for p, s in specs.items() if s.read_only)
            spec = specs[fixed]
            value = {bool: True, int: 7, float: 1.5, str: "x", tuple: ["x"]}[spec.type]
            future = client.set_parameters([Parameter(fixed, value=value)])
            assert ros_helpers.spin_until(ex, future.done, 20.0, f"set {name} {fixed}")
            assert not future.result().results[0].successful, (name, fixed)  # refused: read-only
            assert sum(s.read_only for s in specs.values()) >= 1
    finally:
        ex.shutdown()


def test_no_file_refers_outside_the_repository():
    files = subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True, check=True).stdout.split()
    pattern = re.compile(r"DESIGN\.md|TEAM\.md|\.\./shared|/work/shared")
    hits = []
    for rel in files:
        path = REPO / rel
        if path.suffix in (".png", ".mcap") or not path.is_file():
            continue
        text = path.read_text(errors="replace")
        hits += [f"{rel}: {m.group(0)}" for m in pattern.finditer(text)]
    hits = [h for h in hits if not h.startswith("tests/ros/test_readme_commands.py")]
    assert not hits, hits
