"""The benchmarks (``make bench``: bench/run.py, and bench/latency.py) leave nothing running.

As tests/test_drivers.py does for the other drivers: each benchmark is started with a marker
in its environment, which every process it starts inherits, and stopped in the middle of its
run by SIGINT or SIGTERM; it must exit with 130 / 143 saying so, and no process carrying the
marker may be left.
"""

from __future__ import annotations

import os
import signal
import sys
import uuid

import pytest

import ros_helpers
from test_drivers import _marked, _start

REPO = ros_helpers.REPO


def _stop(proc, sig: int, marker: str, log) -> None:
    os.kill(proc.pid, sig)
    code = proc.wait(timeout=90)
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
    assert ros_helpers.wait_for(lambda: len([p for p in _marked(marker) if p != proc.pid]) >= 1, 60.0), \
        log.read_text(errors="replace")
    _stop(proc, sig, marker, log)
    assert not (tmp_path / "results.json").exists()


def test_the_latency_benchmark_stopped_mid_run_leaves_nothing_running(tmp_path):
    marker = uuid.uuid4().hex
    log = tmp_path / "latency.log"
    proc = _start([sys.executable, str(REPO / "bench" / "latency.py"), "100", "100000"], marker, log)
    # both nodes up (the plant and the ILC), the loop running
    assert ros_helpers.wait_for(lambda: len([p for p in _marked(marker) if p != proc.pid]) >= 2, 60.0), \
        log.read_text(errors="replace")
    _stop(proc, signal.SIGINT, marker, log)
