"""Every executable stops cleanly on SIGINT and on SIGTERM: real processes, real signals.

Each case starts the three executables as ``ros2 run`` would (``<prefix>/lib/<pkg>/<exe>``),
either directly or in the background of a shell script (where a non-interactive shell
starts the job with SIGINT ignored), lets them reach the state under test, then signals
each one and checks: exit status 0, no traceback, exactly one log line saying it stopped
and why, and a complete bag from the recorder (summary section and metadata.yaml).

- idle: the plant waiting for a reference, the ILC waiting for its first record (no plant),
  the recorder with nothing to record;
- mid-trial: plant, ILC and recorder running a loop whose trials last 1 s (real time), the
  signal sent while the plant is publishing a trial's samples.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from ament_index_python.packages import get_package_prefix

import ros_helpers


def _exe(pkg: str, exe: str) -> list[str]:
    return [sys.executable, str(Path(get_package_prefix(pkg)) / "lib" / pkg / exe)]


_STARTED: list["Proc"] = []


@pytest.fixture(autouse=True)
def _kill_leftovers():
    """Whatever a failed case left running is killed (the process groups of every start)."""
    yield
    while _STARTED:
        proc = _STARTED.pop()
        if proc.shell.poll() is None:
            for pid in (proc.pid, proc.shell.pid):
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            try:
                os.killpg(proc.shell.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.shell.wait(timeout=10)


class Proc:
    """One executable, started directly or as a background job of a bash script."""

    def __init__(self, name: str, cmd: list[str], tmp: Path, background: bool) -> None:
        self.name, self.log = name, tmp / f"{name}.log"
        self.pidfile, self.statusfile = tmp / f"{name}.pid", tmp / f"{name}.status"
        out = open(self.log, "wb")
        if background:
            script = '"$@" & child=$!; echo $child > "$PIDFILE"; wait $child; echo $? > "$STATUSFILE"'
            self.shell = subprocess.Popen(["bash", "-c", script, "bash", *cmd], stdout=out, stderr=subprocess.STDOUT,
                                          env=ros_helpers.ros_env(PIDFILE=str(self.pidfile),
                                                                  STATUSFILE=str(self.statusfile)),
                                          cwd=tmp, start_new_session=True)
            _STARTED.append(self)  # (also appended below; killing twice is harmless)
            assert ros_helpers.wait_for(self.pidfile.is_file, 20.0), f"{name}: no pid file"
            assert ros_helpers.wait_for(lambda: self.pidfile.read_text().strip() != "", 5.0)
            self.pid = int(self.pidfile.read_text())
        else:
            self.shell = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=ros_helpers.ros_env(),
                                          cwd=tmp, start_new_session=True)
            self.pid = self.shell.pid
        out.close()
        self.background = background
        _STARTED.append(self)

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def signal(self, sig: int) -> None:
        os.kill(self.pid, sig)

    def wait(self, timeout: float = 30.0) -> int:
        try:
            code = self.shell.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(self.shell.pid, signal.SIGKILL)
            self.shell.wait(timeout=5)
            pytest.fail(f"{self.name} did not stop within {timeout} s after the signal:\n{self.text()[-3000:]}")
        if self.background:
            return int(self.statusfile.read_text())
        return code


def test_a_background_job_of_a_script_starts_with_sigint_ignored(tmp_path):
    """The premise of the background cases: what the executables must override."""
    probe = Proc("probe", [sys.executable, "-c", "import signal, sys; "
                           "sys.exit(7 if signal.getsignal(signal.SIGINT) == signal.SIG_IGN else 8)"], tmp_path, True)
    assert probe.wait() == 7
    direct = Proc("probe2", [sys.executable, "-c", "import signal, sys; "
                             "sys.exit(7 if signal.getsignal(signal.SIGINT) == signal.SIG_IGN else 8)"],
                  tmp_path, False)
    assert direct.wait() == 8


def _plant_file(tmp: Path, rtf: float) -> Path:
    path = tmp / "plant.yaml"
    path.write_text(yaml.safe_dump({"sim_plant": {"ros__parameters": {"real_time_factor": rtf}}}))
    return path


def _wait_log(proc: Proc, needle: str, timeout: float = 60.0) -> None:
    assert ros_helpers.wait_for(lambda: needle in proc.text(), timeout), \
        f"{proc.name}: no '{needle}':\n{proc.text()[-3000:]}"


def _check_stopped(proc: Proc, sig: int) -> str:
    code = proc.wait()
    log = proc.text()
    assert code == 0, f"{proc.name} exited with {code}:\n{log[-3000:]}"
    assert "Traceback" not in log and "RCLError" not in log, log[-3000:]
    name = signal.Signals(sig).name
    assert log.count("stopped (") == 1 and f"stopped ({name})" in log, log[-2000:]
    return log


def _check_bag(folder: Path) -> None:
    from mcap.reader import make_reader

    bag = folder / f"{folder.name}.mcap"
    assert (folder / "metadata.yaml").is_file(), "no metadata.yaml: the bag was not finished"
    with open(bag, "rb") as f:
        assert make_reader(f).get_summary() is not None, "no summary section: the bag was not finished"


@pytest.mark.parametrize("background", [False, True], ids=["direct", "background"])
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_idle_executables_stop_cleanly(tmp_path, sig, background):
    procs = [
        Proc("plant", _exe("sim_plant", "sim_plant_node"), tmp_path, background),
        Proc("recorder", _exe("ilc_qp_ros", "trial_recorder") + ["--output", str(tmp_path / "idle")], tmp_path,
             background),
    ]
    _wait_log(procs[0], "ready:")
    _wait_log(procs[1], "recording ")
    for p in procs:
        p.signal(sig)
    assert "0 trial(s) run" in _check_stopped(procs[0], sig)
    assert "0 trial record(s)" in _check_stopped(procs[1], sig)
    _check_bag(tmp_path / "idle")


@pytest.mark.parametrize("background", [False, True], ids=["direct", "background"])
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_ilc_waiting_for_a_plant_stops_cleanly(tmp_path, sig, background):
    ilc = Proc("ilc", _exe("ilc_qp_ros", "ilc_node") + ["--ros-args", "-p", "start_delay:=0.0"], tmp_path, background)
    _wait_log(ilc, "ILC ready")
    time.sleep(0.5)
    ilc.signal(sig)
    assert "0 trial(s) learned, waiting for the record of reference 0" in _check_stopped(ilc, sig)


@pytest.mark.parametrize("background", [False, True], ids=["direct", "background"])
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_running_loop_stops_cleanly_in_the_middle_of_a_trial(tmp_path, sig, background):
    out = tmp_path / "loop"
    recorder = Proc("recorder", _exe("ilc_qp_ros", "trial_recorder") + ["--output", str(out)], tmp_path, background)
    _wait_log(recorder, "recording ")
    plant = Proc("plant", _exe("sim_plant", "sim_plant_node") + ["--ros-args", "--params-file",
                                                                  str(_plant_file(tmp_path, 1.0))],
                 tmp_path, background)
    ilc = Proc("ilc", _exe("ilc_qp_ros", "ilc_node") + ["--ros-args", "-p", "start_delay:=0.0"], tmp_path, background)
    _wait_log(ilc, "trial 0: rms error")            # one trial learned: the loop runs
    _wait_log(plant, "trial 1 (reference 1)")        # the second 1 s trial has started
    time.sleep(0.3)                                  # ... and is being published, sample by sample
    for p in (plant, ilc, recorder):
        p.signal(sig)
    assert "stopped during trial 1" in _check_stopped(plant, sig)
    assert "1 trial(s) learned" in _check_stopped(ilc, sig)
    _check_stopped(recorder, sig)
    _check_bag(out)
