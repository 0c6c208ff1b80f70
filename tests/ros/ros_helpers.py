"""Helpers for launch-free ROS 2 tests: isolated contexts, spinning until a condition.

Importing this module sets the networking defaults of the project for the whole
test run before rclpy reads them: discovery on localhost only (unless the user
chose a range), ROS_LOCALHOST_ONLY unset, and the ROS domains of the run
(``DOMAIN_SPAN`` from ILC_TEST_DOMAIN_ID on, one per module: ``DOMAIN_OFFSETS``,
applied by tests/ros/conftest.py), so parallel runs on one machine do not see each other.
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

#: The ROS domains of one test run: BASE_DOMAIN_ID + 0 .. DOMAIN_SPAN - 1 in each pytest worker,
#: BASE_DOMAIN_ID being ILC_TEST_DOMAIN_ID (one drawn from the process id when it is unset) plus
#: DOMAIN_SPAN per worker before it (``make test`` runs two). Two runs whose bases are
#: DOMAIN_SPAN x workers or more apart never share a domain. Domains up to MAX_DOMAIN_ID map to
#: UDP ports below Linux's ephemeral range.
DOMAIN_SPAN = 4
MAX_DOMAIN_ID = 101

#: The offset of each test module's domain from the base (modules not listed: 0), so that two runs
#: with one base running different modules at once, and a module and the left-overs of the module
#: before it, do not see each other's messages. test_readme_commands runs its three loops at once
#: in offsets 1, 2 and 3.
DOMAIN_OFFSETS = {
    "test_bad_input": 1, "test_demo": 2, "test_demo_overrides": 3, "test_faults": 1, "test_identified_node": 2,
    "test_ilc_loop": 3, "test_liveness": 2, "test_long_trials": 3, "test_namespaces": 1, "test_plant_node": 2,
    "test_readme_commands": 1, "test_report": 2, "test_signals": 3, "test_smoke_dds": 3, "test_soak_short": 1,
    "test_supervisor_node": 2, "test_trial_runner": 3, "test_two_link": 1,
}


def _base_domain() -> tuple[int, int]:
    """The run's base, ILC_TEST_DOMAIN_ID (or one drawn from the process id), and this process's:
    the run's plus DOMAIN_SPAN per pytest-xdist worker before this one (a child process started
    with ILC_TEST_DOMAIN_ID=RUN_BASE_DOMAIN_ID inherits the worker's variables and gets the same)."""
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1") or 1)
    worker = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0").removeprefix("gw") or 0)
    top = MAX_DOMAIN_ID - DOMAIN_SPAN * workers + 1
    raw = os.environ.get("ILC_TEST_DOMAIN_ID", "")
    base = int(raw) if raw else random.Random(os.getppid() if workers > 1 else os.getpid()).randint(1, top)
    if not 0 <= base <= top:
        raise ValueError(f"ILC_TEST_DOMAIN_ID={raw}: a test run of {workers} worker(s) uses it and the "
                         f"{DOMAIN_SPAN * workers - 1} domains after it, so it must be 0 .. {top}")
    return base, base + DOMAIN_SPAN * worker


def run_domain(offset: int) -> int:
    """The domain ``offset`` of this test run (0 .. DOMAIN_SPAN - 1)."""
    if not 0 <= offset < DOMAIN_SPAN:
        raise ValueError(f"domain offset {offset}: a test run has {DOMAIN_SPAN} domains")
    return BASE_DOMAIN_ID + offset


def use_module_domain(module: str) -> int:
    """Set ROS_DOMAIN_ID (this process, the contexts and children made after) to ``module``'s domain."""
    domain = run_domain(DOMAIN_OFFSETS.get(module.rpartition(".")[2], 0))
    os.environ["ROS_DOMAIN_ID"] = str(domain)
    return domain


def domain_id() -> int:
    """The ROS domain in use now (the current module's)."""
    return int(os.environ["ROS_DOMAIN_ID"])


def _set_ros_env() -> int:
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.pop("ROS_LOCALHOST_ONLY", None)
    os.environ["ROS_DOMAIN_ID"] = str(BASE_DOMAIN_ID)
    prefix = sys.prefix
    paths = os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep)
    if prefix not in paths:
        os.environ["AMENT_PREFIX_PATH"] = os.pathsep.join([prefix] + [p for p in paths if p])
    return BASE_DOMAIN_ID


RUN_BASE_DOMAIN_ID, BASE_DOMAIN_ID = _base_domain()
_set_ros_env()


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


def learned_errors(context, nodes: Iterable, ilc, trials: int, timeout_s: float = 400.0) -> list[float]:
    """Spin ``nodes`` until the ILC node ``ilc`` has learned from ``trials`` trials; its supervisor's
    kept-sample RMS errors, one per trial. (A wall-clock budget: 120 s were too short for a streamed
    run at load 8 on 2 cores.)"""
    ex = make_executor(context, nodes)
    try:
        spin_asserting(ex, lambda: len(ilc.supervisor.history) >= trials, f"{trials} trials", timeout_s)
    finally:
        ex.shutdown()
    return list(ilc.supervisor.history)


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
