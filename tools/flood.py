#!/usr/bin/env python3
"""A hostile neighbour: floods every topic that other nodes subscribe to with malformed messages.

    tools/flood.py --rate 1500 --duration 60

The flooder finds the topics from the ROS graph (every topic some other node subscribes to,
``/rosout`` and ``/parameter_events`` excepted), and publishes on each, round robin, messages
that break the topic contract: empty messages, NaN and Inf values, wrong lengths, a bad
header, wrong labels, a negative trial index. It subscribes to the ``Float64MultiArray``
topics itself, so once it has seen a real message it also sends copies of it with one value
turned into NaN or Inf, one value too few, or a bad data offset: garbage that looks right at
first sight. Each topic gets two publishers, one with the QoS its subscribers ask for
(the contract's, reliable and volatile) and one reliable and transient-local with a history
of 10 (so every late subscriber also gets a burst of garbage on matching). It keeps looking
for new topics every second, and prints what it sent when it stops (SIGINT, SIGTERM or the
end of ``--duration``).
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import time
from pathlib import Path
from typing import Any, Callable

sys.path.insert(0, str(Path(__file__).resolve().parent))
from procs import ros_defaults  # noqa: E402

ros_defaults()

_SKIP = {"/rosout", "/parameter_events"}
_TYPES = {
    "std_msgs/msg/Float64MultiArray": ("std_msgs.msg", "Float64MultiArray"),
    "sensor_msgs/msg/JointState": ("sensor_msgs.msg", "JointState"),
    "diagnostic_msgs/msg/DiagnosticArray": ("diagnostic_msgs.msg", "DiagnosticArray"),
}


def _cls(type_name: str) -> Any:
    module, name = _TYPES[type_name]
    return getattr(__import__(module, fromlist=[name]), name)


def _multiarray_garbage(seen: Any | None) -> list[Callable[[], Any]]:
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension

    def arr(labels: list[tuple[str, int]], offset: int, data: list[float]) -> Float64MultiArray:
        m = Float64MultiArray()
        sizes = [s for _, s in labels]
        m.layout.dim = [MultiArrayDimension(label=lab, size=s, stride=int(math.prod(sizes[i:])))
                        for i, (lab, s) in enumerate(labels)]
        m.layout.data_offset = offset
        m.data = data
        return m

    out: list[Callable[[], Any]] = [
        Float64MultiArray,
        lambda: arr([("sample", 100), ("channel", 1)], 1, [1.0] + [math.nan] * 100),
        lambda: arr([("sample", 100), ("channel", 1)], 1, [2.0] + [math.inf] * 100),
        lambda: arr([("sample", 99), ("channel", 1)], 1, [3.0] + [0.0] * 99),
        lambda: arr([("sample", 100), ("channel", 1)], 1, [-1.0] + [0.0] * 100),
        lambda: arr([("time", 100)], 0, [0.0] * 100),
        lambda: arr([("signal:position,velocity,applied_torque,demanded_torque,saturated", 5), ("sample", 101),
                     ("joint", 1)], 2, [0.0, 0.0] + [math.nan] * 505),
        lambda: arr([("signal:position,velocity,applied_torque,demanded_torque,saturated", 5), ("sample", 101),
                     ("joint", 1)], 2, [0.0] * 300),
    ]
    if seen is not None:
        def corrupt(kind: str) -> Any:
            m = Float64MultiArray()
            m.layout.dim = [MultiArrayDimension(label=d.label, size=d.size, stride=d.stride) for d in seen.layout.dim]
            m.layout.data_offset = seen.layout.data_offset
            data = list(seen.data)
            if kind == "nan":
                data[len(data) // 2] = math.nan
            elif kind == "inf":
                data[-1] = -math.inf
            elif kind == "short":
                data = data[:-1]
            m.data = data
            if kind == "offset":
                m.layout.data_offset = seen.layout.data_offset + 1
            return m
        out += [lambda k=k: corrupt(k) for k in ("nan", "inf", "short", "offset")]
    return out


def _joint_state_garbage() -> list[Callable[[], Any]]:
    from sensor_msgs.msg import JointState

    def js(names, pos, vel, eff) -> JointState:
        m = JointState()
        m.name, m.position, m.velocity, m.effort = names, pos, vel, eff
        return m

    return [JointState, lambda: js(["joint1"], [math.nan], [0.0], [0.0]),
            lambda: js(["joint1"], [0.0, 1.0], [0.0], []), lambda: js(["joint1"], [math.inf], [math.inf], [1e300])]


def _diagnostics_garbage() -> list[Callable[[], Any]]:
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    def diag(values: list[tuple[str, str]]) -> DiagnosticArray:
        st = DiagnosticStatus(level=b"\x01", name="ilc_qp_ros: learning", message="garbage",
                              values=[KeyValue(key=k, value=v) for k, v in values])
        return DiagnosticArray(status=[st])

    return [DiagnosticArray, lambda: diag([]), lambda: diag([("trial", "nan"), ("rms_error", "x")]),
            lambda: diag([("trial", "-1"), ("saturated_samples", "1.5")])]


class Flooder:
    def __init__(self, node: Any) -> None:
        self.node = node
        self.pubs: dict[str, list[Any]] = {}
        self.types: dict[str, str] = {}
        self.seen: dict[str, Any] = {}
        self.sent: dict[str, int] = {}
        self._i = 0
        self._own = node.get_fully_qualified_name()

    def discover(self) -> None:
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        for topic, types in self.node.get_topic_names_and_types():
            if topic in _SKIP or topic in self.pubs or not types or types[0] not in _TYPES:
                continue
            subs = [i for i in self.node.get_subscriptions_info_by_topic(topic)
                    if f"{i.node_namespace.rstrip('/')}/{i.node_name}" != self._own]
            if not subs:
                continue
            msg_type = _cls(types[0])
            asked = subs[0].qos_profile
            contract = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=asked.reliability,
                                  durability=asked.durability)
            latched = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                                 durability=DurabilityPolicy.TRANSIENT_LOCAL)
            self.pubs[topic] = [self.node.create_publisher(msg_type, topic, q) for q in (contract, latched)]
            self.types[topic] = types[0]
            if types[0] == "std_msgs/msg/Float64MultiArray":
                self.node.create_subscription(msg_type, topic, lambda m, t=topic: self._remember(t, m),
                                              QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                                         durability=DurabilityPolicy.VOLATILE))
            print(f"flooding {topic} ({types[0]}; {len(subs)} subscriber(s))", flush=True)

    def _remember(self, topic: str, msg: Any) -> None:
        if msg.data and msg.layout.dim:
            self.seen[topic] = msg

    def publish_one(self) -> None:
        if not self.pubs:
            return
        topics = sorted(self.pubs)
        topic = topics[self._i % len(topics)]
        kind = self.types[topic]
        if kind == "std_msgs/msg/Float64MultiArray":
            makers = _multiarray_garbage(self.seen.get(topic))
        elif kind == "sensor_msgs/msg/JointState":
            makers = _joint_state_garbage()
        else:
            makers = _diagnostics_garbage()
        msg = makers[(self._i // len(topics)) % len(makers)]()
        self.pubs[topic][(self._i // (len(topics) * len(makers))) % 2].publish(msg)
        self.sent[topic] = self.sent.get(topic, 0) + 1
        self._i += 1


def main(argv: list[str] | None = None) -> int:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rate", type=float, default=1500.0, help="messages per second over all topics (1500)")
    ap.add_argument("--duration", type=float, default=0.0, help="seconds to flood; 0 = until stopped")
    a = ap.parse_args(argv)
    stop = {"sig": None}

    def on_signal(signum: int, _frame: Any) -> None:
        stop["sig"] = signum

    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, on_signal)
    from rclpy.signals import SignalHandlerOptions

    ctx = rclpy.Context()
    rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = rclpy.create_node("flooder", context=ctx)
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        flood = Flooder(node)
        t0 = time.monotonic()
        next_discovery = t0
        sent = 0
        while stop["sig"] is None and (not a.duration or time.monotonic() - t0 < a.duration):
            now = time.monotonic()
            if now >= next_discovery:
                flood.discover()
                next_discovery = now + 1.0
            due = int((now - t0) * a.rate) - sent
            if flood.pubs:
                for _ in range(due):
                    flood.publish_one()
            sent += due
            ex.spin_once(timeout_sec=0.001)
        elapsed = time.monotonic() - t0
        total = sum(flood.sent.values())
        print(f"flooder: {total} messages in {elapsed:.1f} s ({total / max(elapsed, 1e-9):.0f}/s) on "
              f"{len(flood.sent)} topic(s): " + ", ".join(f"{t} {n}" for t, n in sorted(flood.sent.items())),
              flush=True)
        node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)
    return 0


if __name__ == "__main__":
    sys.exit(main())
