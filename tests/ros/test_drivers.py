"""The drivers (``make demo``, ``make paper``, ``make soak``, the benchmarks) leave nothing running.

Each driver is started with a marker in its environment, which every process it starts
inherits; it is stopped in the middle of its run (its nodes learning) by SIGINT, by SIGTERM
(what ``timeout``, systemd and docker send) or by SIGKILL (no clean-up possible: the kernel's
parent-death signal stops the children). Afterwards no process carrying the marker may be left.
The benchmarks (bench/run.py, a case running in its child; bench/latency.py, its nodes up) are
stopped the same way and must exit with 130 / 143 saying so.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

import ros_helpers

REPO = ros_helpers.REPO


def _marked(marker: str) -> list[int]:
    """PIDs of live processes whose environment holds the marker."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            if f"ILC_DRIVER_MARKER={marker}".encode() in (d / "environ").read_bytes():
                state = next(line for line in (d / "status").read_text().splitlines() if line.startswith("State:"))
                if "Z" not in state.split()[1]:
                    out.append(int(d.name))
        except (OSError, StopIteration):
            continue
    return out


def _start(cmd: list[str], marker: str, log: Path) -> subprocess.Popen:
    env = ros_helpers.ros_env(ILC_DRIVER_MARKER=marker)
    env["ILC_BENCH_DOMAIN_ID"] = env["ROS_DOMAIN_ID"]   # bench/latency.py: the test run's domain
    return subprocess.Popen(cmd, stdout=open(log, "wb"), stderr=subprocess.STDOUT, cwd=REPO,
                            env=env, start_new_session=True)


def _wait_for_learning(logs: Path, what: str, timeout: float = 240.0) -> None:
    log = logs / "ilc_node.log"
    ok = ros_helpers.wait_for(lambda: log.is_file() and "trial 2:" in log.read_text(errors="replace"), timeout)
    assert ok, f"{what}: the ILC never learned 3 trials"


def _stop_and_check(proc: subprocess.Popen, sig: int, marker: str, log: Path) -> None:
    children = [p for p in _marked(marker) if p != proc.pid]
    assert len(children) >= 3, f"expected the driver's nodes to be running, found {children}"
    os.kill(proc.pid, sig)
    code = proc.wait(timeout=60)
    text = log.read_text(errors="replace")
    if sig == signal.SIGKILL:
        assert code == -signal.SIGKILL
    else:
        assert code == 128 + sig, f"exit {code}:\n{text[-3000:]}"
        assert f"stopped by {signal.Signals(sig).name}" in text and "Traceback" not in text, text[-3000:]
    left = ros_helpers.wait_for(lambda: not _marked(marker), 30.0)
    assert left, f"processes left running after {signal.Signals(sig).name}: {_marked(marker)}"


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGKILL], ids=["SIGINT", "SIGTERM", "SIGKILL"])
def test_the_demo_driver_stopped_mid_run_leaves_nothing_running(tmp_path, sig):
    marker = uuid.uuid4().hex
    proc = _start([sys.executable, str(REPO / "tools" / "demo.py"), "--trials", "2000", "--out", str(tmp_path)],
                  marker, tmp_path / "driver.log")
    _wait_for_learning(tmp_path / "feasible" / "logs", "demo")
    _stop_and_check(proc, sig, marker, tmp_path / "driver.log")


def test_the_soak_driver_stopped_by_sigterm_leaves_nothing_running(tmp_path):
    marker = uuid.uuid4().hex
    proc = _start([sys.executable, str(REPO / "tools" / "soak.py"), "--trials", "5000", "--out",
                   str(tmp_path / "soak.json"), "--work", str(tmp_path / "work")], marker, tmp_path / "driver.log")
    log = tmp_path / "work" / "ilc.log"
    assert ros_helpers.wait_for(lambda: log.is_file() and "trial 2:" in log.read_text(errors="replace"), 120.0)
    _stop_and_check(proc, signal.SIGTERM, marker, tmp_path / "driver.log")


def test_the_paper_driver_stopped_by_sigint_leaves_nothing_running(tmp_path):
    marker = uuid.uuid4().hex
    proc = _start([sys.executable, str(REPO / "tools" / "paper.py"), "--trials", "2000", "--out", str(tmp_path)],
                  marker, tmp_path / "driver.log")
    _wait_for_learning(tmp_path / "feasible-unconstrained" / "logs", "paper")
    _stop_and_check(proc, signal.SIGINT, marker, tmp_path / "driver.log")
    time.sleep(0.1)


def _stop_bench(proc, sig: int, marker: str, log) -> None:
    os.kill(proc.pid, sig)
    code = proc.wait(timeout=240)  # a wall-clock budget: its children get 15 s each to stop, on a loaded machine
    text = log.read_text(errors="replace")
    assert code == 128 + sig, f"exit {code}:\n{text[-3000:]}"
    assert f"stopped by {signal.Signals(sig).name}" in text, text[-3000:]
    left = ros_helpers.wait_for(lambda: not _marked(marker), 30.0)
    assert left, f"processes left running after {signal.Signals(sig).name}: {_marked(marker)}"


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_the_benchmark_stopped_during_a_case_leaves_nothing_running(tmp_path, sig):
    marker = uuid.uuid4().hex
    log = tmp_path / "bench.log"
    proc = _start([sys.executable, str(REPO / "bench" / "run.py"), "--p", "1000", "--no-latency", "--no-stress",
                   "--out", str(tmp_path / "results.json")], marker, log)
    # a case runs in a child process of its own
    assert ros_helpers.wait_for(lambda: len([p for p in _marked(marker) if p != proc.pid]) >= 1, 180.0), \
        log.read_text(errors="replace")
    _stop_bench(proc, sig, marker, log)
    assert not (tmp_path / "results.json").exists()


def test_the_latency_benchmark_stopped_mid_run_leaves_nothing_running(tmp_path):
    marker = uuid.uuid4().hex
    log = tmp_path / "latency.log"
    proc = _start([sys.executable, str(REPO / "bench" / "latency.py"), "100", "100000"], marker, log)
    # both nodes up (the plant and the ILC), the loop running
    assert ros_helpers.wait_for(lambda: len([p for p in _marked(marker) if p != proc.pid]) >= 2, 180.0), \
        log.read_text(errors="replace")
    _stop_bench(proc, signal.SIGINT, marker, log)


_CONVERTING_DRIVER = """
import os, signal, sys, time
sys.path.insert(0, {tools!r})
import procs

def main(argv):
    try:  # as pybind11 does to an exception raised by a signal handler inside rclpy's take_message
        if {send}:
            os.kill(os.getpid(), signal.{sig})
        time.sleep(0.5)
        raise ValueError("no signal")
    except BaseException as exc:
        raise RuntimeError("Unable to convert call argument '0' to Python object") from exc

sys.exit(procs.guarded(main, name="driver"))
"""


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_a_signal_whose_exception_a_c_extension_converted_still_stops_the_driver_by_that_signal(sig):
    """The demo driver, SIGTERM arriving inside rclpy's take_message, exited 1 with pybind11's
    'Unable to convert call argument' instead of 143: guarded() now takes whatever ends main
    after a stop signal as that signal's stop; without a signal the error stays an error."""
    tools = str(ros_helpers.REPO / "tools")
    for send, want in ((True, 128 + int(getattr(signal, sig))), (False, 1)):
        out = subprocess.run([sys.executable, "-c", _CONVERTING_DRIVER.format(tools=tools, send=send, sig=sig)],
                             capture_output=True, text=True, timeout=60)
        assert out.returncode == want, out.stderr[-2000:]
        if send:
            assert f"driver stopped by {sig} (it surfaced as RuntimeError" in out.stderr, out.stderr
        else:
            assert "RuntimeError: Unable to convert" in out.stderr and "stopped by" not in out.stderr
