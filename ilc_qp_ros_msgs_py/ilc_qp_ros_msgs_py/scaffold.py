"""What every executable of the project shares: parameters from specs, refused-input
reporting, diagnostic levels, and one ``main()`` that handles ``--help``, SIGINT and SIGTERM.

:func:`run_node` is the whole life of a node process:

- ``-h``/``--help`` (before ``--ros-args``) prints the usage and every parameter, exit 0;
- the node gets its own ``rclpy.Context``, and this module installs handlers for SIGINT
  and SIGTERM itself, also where the process inherited SIGINT as ignored (a program
  started in the background by a shell script does): either signal ends the spin loop
  within ``POLL_S``, the node's ``shutdown()`` hook runs (a recorder finishes its bag, the
  ILC waits for its solver thread), one log line says the node stopped and why, and the
  process exits with status 0. ``docker stop``, systemd and ``ros2 launch`` all send
  SIGTERM (``ros2 launch`` SIGINT first);
- a start-up error that names a bad parameter is one fatal log line and exit status 2.
"""

from __future__ import annotations

import enum
import signal
import sys
import time
from typing import Any, Callable, Iterable, Mapping, Protocol

from .cli import print_usage, wants_help
from .fields import FieldSpec

__all__ = ["Level", "descriptor", "declare_all", "publish_status", "RefusalReporter", "StartupError", "run_node",
           "POLL_S", "LOG_PERIOD_S"]

#: Longest time between a signal and the end of the spin loop, s.
POLL_S = 0.1
#: Seconds between two log lines (and input statuses) of the same kind of refused input.
LOG_PERIOD_S = 2.0


class Level(enum.IntEnum):
    """``diagnostic_msgs/DiagnosticStatus`` levels."""

    OK = 0
    WARN = 1
    ERROR = 2
    STALE = 3

    @property
    def byte(self) -> bytes:
        """The level as the message field wants it."""
        return bytes([int(self)])


class StartupError(Exception):
    """Base for errors that mean "this configuration cannot start" (logged without a traceback)."""


def descriptor(spec: FieldSpec):
    """The ``rcl_interfaces/ParameterDescriptor`` of one parameter (type, description, range, read-only)."""
    import math

    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType

    types = {float: ParameterType.PARAMETER_DOUBLE, int: ParameterType.PARAMETER_INTEGER,
             str: ParameterType.PARAMETER_STRING, bool: ParameterType.PARAMETER_BOOL}
    arrays = {str: ParameterType.PARAMETER_STRING_ARRAY, float: ParameterType.PARAMETER_DOUBLE_ARRAY}
    kind = types[spec.type] if spec.item is None else arrays[spec.item]  # an item type: an array
    d = ParameterDescriptor(name=spec.name, type=kind, description=spec.text, read_only=spec.read_only,
                            dynamic_typing=spec.per_joint)  # a value, or a list of one per joint
    if spec.type is float and not math.isnan(spec.default):
        d.floating_point_range = [FloatingPointRange(
            from_value=float(-1e300 if spec.low is None else spec.low),
            to_value=float(1e300 if spec.high is None else spec.high), step=0.0)]
    elif spec.type is int:
        d.integer_range = [IntegerRange(from_value=int(-(2**63) if spec.low is None else spec.low),
                                        to_value=int(2**63 - 1 if spec.high is None else spec.high), step=1)]
    if spec.choices:
        d.additional_constraints = "one of: " + ", ".join(spec.choices)
    if spec.read_only:
        d.additional_constraints = (d.additional_constraints + "; " if d.additional_constraints else "") + \
            "fixed once the node has started"
    return d


def declare_all(node: Any, specs: Mapping[str, FieldSpec], error: Callable[[str, str], Exception]) -> dict[str, Any]:
    """Declare every parameter of ``specs`` on ``node``; the values in force (overrides applied).

    A value of the wrong type or out of range in a params file or ``-p`` override raises
    ``error(name, why)``.
    """
    from rclpy.exceptions import InvalidParameterTypeException, ParameterException
    from rclpy.parameter import Parameter

    values: dict[str, Any] = {}
    for name, spec in specs.items():
        default = list(spec.default) if spec.type is tuple else spec.default
        if spec.type is tuple and not default:  # rclpy would take [] for a byte array: declare the type instead
            default = Parameter.Type.STRING_ARRAY if spec.item is str else Parameter.Type.DOUBLE_ARRAY
        try:
            value = node.declare_parameter(name, default, descriptor(spec)).value
            if spec.type is tuple or (spec.per_joint and not isinstance(value, (str, int, float))):
                value = tuple(value) if value is not None else ()
            values[name] = value
        except InvalidParameterTypeException as exc:
            raise error(name, f"wrong type ({exc}); write floats with a decimal point") from None
        except ParameterException as exc:
            raise error(name, str(exc)) from None
    return values


class _Publisher(Protocol):
    def publish(self, msg: Any) -> None: ...


class RefusalReporter:
    """Counts refused input by kind; logs it and publishes a status at most once per kind per period.

    Each report is one log line (``WARN``, or ``INFO`` for kinds that normal operation
    produces) and one ``DiagnosticStatus`` named ``status_name`` with the kind, the count,
    how many of that kind went unreported since the last report, and ``context()``'s values.

    Attributes:
        counts: refusals by kind since start. logged: reports made (log lines).
        last_message: the text of the last refusal.
    """

    def __init__(self, node: Any, publisher: _Publisher, *, status_name: str, hardware_id: str, topic: str,
                 context: Callable[[], Mapping[str, str]] = dict, period_s: float = LOG_PERIOD_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._node, self._pub = node, publisher
        self.status_name, self.hardware_id, self.topic = status_name, hardware_id, topic
        self._context, self.period_s, self._clock = context, period_s, clock
        self.counts: dict[str, int] = {}
        self._suppressed: dict[str, int] = {}
        self._last: dict[str, float] = {}
        self.logged = 0
        self.last_message = ""

    def refuse(self, kind: str, text: str, level: Level = Level.WARN) -> bool:
        """Count one refusal; report it unless this kind was reported within the period. True if reported."""
        kind = str(kind)
        self.counts[kind] = self.counts.get(kind, 0) + 1
        self.last_message = text
        now = self._clock()
        if now - self._last.get(kind, -float("inf")) < self.period_s:
            self._suppressed[kind] = self._suppressed.get(kind, 0) + 1
            return False
        self._last[kind] = now
        unreported = self._suppressed.pop(kind, 0)
        n = self.counts[kind]
        line = text + (f" ({n} so far" + (f", {unreported} not logged" if unreported else "") + ")" if n > 1 else "")
        # One call site per severity: rclpy refuses a logging call site whose severity changes.
        if level >= Level.WARN:
            self._node.get_logger().warning(line)
        else:
            self._node.get_logger().info(line)
        self.logged += 1
        self.publish_status(level, text, {"kind": kind, "count": str(n), "not_reported": str(unreported)})
        return True

    def publish_status(self, level: Level, message: str, values: Mapping[str, str]) -> None:
        publish_status(self._node, self._pub, self.status_name, self.hardware_id, level, message,
                       {"topic": self.topic, **values, **self._context()})


def publish_status(node: Any, publisher: _Publisher, name: str, hardware_id: str, level: Level, message: str,
                   values: Mapping[str, Any]) -> None:
    """Publish one ``DiagnosticStatus`` (in a ``DiagnosticArray`` stamped with the node's clock).

    ``/diagnostics`` is shared by every robot of the graph: the status carries the node's
    namespace (key ``namespace``) so that a reader can tell the loops apart.
    """
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    values = {"namespace": node.get_namespace(), **values}
    status = DiagnosticStatus(level=Level(level).byte, name=name, hardware_id=hardware_id, message=message,
                              values=[KeyValue(key=str(k), value=str(v)) for k, v in values.items()])
    msg = DiagnosticArray(status=[status])
    msg.header.stamp = node.get_clock().now().to_msg()
    publisher.publish(msg)


class _Stop:
    def __init__(self) -> None:
        self.signal: int | None = None

    def __call__(self, signum: int, _frame: Any) -> None:
        if self.signal is None:
            self.signal = signum


def run_node(make_node: Callable[[Any], Any], *, prog: str, summary: str,
             options: Iterable[tuple[str, object, str]] = (), argv: list[str] | None = None,
             startup_errors: tuple[type[BaseException], ...] = (StartupError,)) -> int:
    """Run one node until SIGINT or SIGTERM; return the process exit status.

    Args:
        make_node: builds the node on the given ``rclpy.Context``. The node may define
            ``drain(spin_once)`` (called first when it is asked to stop: it may spin the
            executor, ``spin_once(timeout_s)``, to take messages still queued),
            ``shutdown()`` (called once, before it is destroyed) and ``stop_summary()``
            (text added to the "stopped" log line).
        prog, summary, options: what ``--help`` prints (options: name, default, text).
        argv: the process arguments (``sys.argv`` by default), ROS arguments included.
        startup_errors: exceptions of ``make_node`` that mean a bad configuration: one
            fatal log line, exit status 2.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    args = list(sys.argv if argv is None else argv)
    if wants_help(args):
        print_usage(prog, summary, options)
        return 0
    stop = _Stop()
    # Our own handlers, installed before anything slow: they also replace a SIG_IGN that a
    # shell gives background jobs for SIGINT, so the node stops on Ctrl-C or `kill -INT`.
    previous = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    context = rclpy.Context()
    rclpy.init(args=args, context=context, signal_handler_options=SignalHandlerOptions.NO)
    executor = SingleThreadedExecutor(context=context)
    node = None
    status = 0
    try:
        try:
            node = make_node(context)
        except startup_errors as exc:
            rclpy.logging.get_logger(prog).fatal(f"cannot start: {exc}")
            return 2
        executor.add_node(node)
        while stop.signal is None and context.ok():
            executor.spin_once(timeout_sec=POLL_S)
    except ExternalShutdownException:
        pass
    finally:
        if node is not None:
            why = signal.Signals(stop.signal).name if stop.signal is not None else "shutdown"
            try:
                if hasattr(node, "drain"):  # take what is still queued (a recorder's last messages)
                    node.drain(lambda timeout: executor.spin_once(timeout_sec=timeout))
                if hasattr(node, "shutdown"):
                    node.shutdown()
            except Exception as exc:  # noqa: BLE001 - report and still exit cleanly
                node.get_logger().error(f"error while stopping: {exc!r}")
                status = 1
            extra = node.stop_summary() if hasattr(node, "stop_summary") else ""
            node.get_logger().info(f"stopped ({why})" + (f": {extra}" if extra else ""))
            executor.remove_node(node)
            node.destroy_node()
        executor.shutdown()
        if context.ok():
            rclpy.shutdown(context=context)
        for s, handler in previous.items():
            signal.signal(s, handler)
    return status
