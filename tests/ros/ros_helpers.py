"""Helpers for launch-free ROS 2 tests: isolated contexts, spinning until a condition.

Importing this module sets the networking defaults of the project for the whole
test run before rclpy reads them: discovery on localhost only (unless the user
chose a range), ROS_LOCALHOST_ONLY unset, and one ROS_DOMAIN_ID per test run,
so parallel runs on one machine do not see each other.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tools"))

from procs import stop_group  # noqa: E402  (tools/procs.py: one way to stop a process group)


def _set_ros_env() -> int:
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.pop("ROS_LOCALHOST_ONLY", None)
    # One domain per test run: pid-seeded, in the range Fast DDS maps to free ports.
    domain = int(os.environ.get("ILC_TEST_DOMAIN_ID", random.Random(os.getpid()).randint(1, 100)))
    os.environ["ROS_DOMAIN_ID"] = str(domain)
    prefix = sys.prefix
    paths = os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep)
    if prefix not in paths:
        os.environ["AMENT_PREFIX_PATH"] = os.pathsep.join([prefix] + [p for p in paths if p])
    return domain


DOMAIN_ID = _set_ros_env()


def ros_env(**extra: str) -> dict[str, str]:
    """Environment for a child ROS process of this test run (same domain, localhost)."""
    env = dict(os.environ)
    env.pop("ROS_LOCALHOST_ONLY", None)
    env.update(extra)
    return env


@dataclass
class SpinResult:
    """What :func:`spin_until` saw: whether the condition held, and after how long."""

    ok: bool
    elapsed_s: float
    timeout_s: float
    what: str

    def __bool__(self) -> bool:
        return self.ok

    def __str__(self) -> str:
        if self.ok:
            return f"{self.what}: held after {self.elapsed_s:.2f} s"
        return f"{self.what}: timed out after {self.timeout_s:.1f} s"


def spin_until(
    executor,
    condition: Callable[[], bool],
    timeout_s: float = 10.0,
    what: str = "condition",
    step_s: float = 0.02,
) -> SpinResult:
    """Spin ``executor`` until ``condition()`` is true or ``timeout_s`` passes.

    Returns a :class:`SpinResult` that is truthy on success and says which
    happened, so ``assert spin_until(...)`` prints a useful message.
    """
    start = time.monotonic()
    while True:
        if condition():
            return SpinResult(True, time.monotonic() - start, timeout_s, what)
        if time.monotonic() - start > timeout_s:
            return SpinResult(False, time.monotonic() - start, timeout_s, what)
        executor.spin_once(timeout_sec=step_s)


def spin_asserting(executor, condition: Callable[[], bool], what: str, timeout_s: float = 15.0) -> None:
    """:func:`spin_until`, failing the test with its message when ``condition`` does not hold in time."""
    result = spin_until(executor, condition, timeout_s, what)
    assert result, str(result)


def wait_for(condition: Callable[[], bool], timeout_s: float, step_s: float = 0.05) -> bool:
    """Poll ``condition`` (no spinning) until it holds or ``timeout_s`` passes; return which."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(step_s)
    return True


def track(context, node):
    """Register ``node`` for destruction when the test's context ends (see conftest)."""
    context.test_nodes.append(node)
    return node


def make_executor(context, nodes: Iterable = (), multi_threaded: bool = False):
    """An executor bound to ``context`` with ``nodes`` added."""
    from rclpy.executors import MultiThreadedExecutor, SingleThreadedExecutor

    ex = (MultiThreadedExecutor(num_threads=4, context=context) if multi_threaded
          else SingleThreadedExecutor(context=context))
    for n in nodes:
        ex.add_node(n)
    return ex


def start_process(args: list[str], log_path: Path, **env: str) -> subprocess.Popen:
    """Start a child process (own session, so the whole group can be signalled)."""
    log = open(log_path, "wb")
    return subprocess.Popen(
        args, stdout=log, stderr=subprocess.STDOUT, env=ros_env(**env), cwd=REPO, start_new_session=True
    )


def stop_process(proc: subprocess.Popen, sig: int | None = None, timeout_s: float = 10.0) -> int:
    """Signal a child's process group (SIGINT by default), wait, kill if it hangs."""
    return stop_group(proc, ((signal.SIGINT if sig is None else sig, timeout_s), (signal.SIGKILL, 5.0)))
