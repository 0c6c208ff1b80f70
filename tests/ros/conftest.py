"""Fixtures of the ROS tests: an isolated rclpy.Context per test, executors, child processes, the loop.

Importing ``ros_helpers`` first sets the project's networking environment (discovery on
localhost, the ROS domains of the test run) before rclpy reads it; each module runs in its own
domain of the run (``ros_helpers.DOMAIN_OFFSETS``: ILC_TEST_DOMAIN_ID + 0 .. 3, plus 4 per pytest
worker before this one).
"""

from __future__ import annotations

import pytest

import ros_helpers  # noqa: F401  (sets the ROS networking environment first)


@pytest.fixture(scope="module", autouse=True)
def module_domain(request):
    """Every ROS context and child process of the module in the module's domain (ros_helpers.DOMAIN_OFFSETS)."""
    return ros_helpers.use_module_domain(request.module.__name__)


@pytest.fixture
def ros_context():
    """A fresh, initialised ``rclpy.Context``, shut down after the test.

    rclpy does not destroy a context's nodes at shutdown, and a node that lives on keeps
    its DDS endpoints (latched references included) visible to later tests: nodes made
    with ``ros_helpers.track(ctx, node)`` (or by ``ros_nodes``) are destroyed first.
    """
    import rclpy

    with rclpy.Context() as ctx:
        ctx.test_nodes = []
        try:
            yield ctx
        finally:
            for node in reversed(ctx.test_nodes):
                try:
                    node.destroy_node()
                except Exception:  # noqa: BLE001 - already destroyed
                    pass


@pytest.fixture
def executor(ros_context):
    """A single-threaded executor on the test's context; nodes added to it are destroyed after."""
    ex = ros_helpers.make_executor(ros_context)
    yield ex
    for node in list(ex.get_nodes()):
        ex.remove_node(node)
        node.destroy_node()
    ex.shutdown()


@pytest.fixture
def processes(tmp_path):
    """Start child processes with ``processes.start(name, args)``; all are stopped after the test."""

    class _Procs:
        def __init__(self):
            self.items = []

        def start(self, name, args, **env):
            log = tmp_path / f"{name}.log"
            proc = ros_helpers.start_process(args, log, **env)
            self.items.append((name, proc, log))
            return proc

        def log(self, name):
            for n, _, log in self.items:
                if n == name:
                    return log.read_text(errors="replace")
            raise KeyError(name)

    procs = _Procs()
    yield procs
    for _, proc, _ in procs.items:
        ros_helpers.stop_process(proc)


@pytest.fixture
def loop_factory(ros_context):
    """Make in-process loops (``harness.Loop``); each is closed after the test."""
    from harness import Loop

    made: list = []

    def make(**kw):
        lp = Loop(ros_context, **kw)
        made.append(lp)
        return lp

    yield make
    for lp in made:
        lp.close()
