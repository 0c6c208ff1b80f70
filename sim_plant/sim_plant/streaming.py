"""``sim_plant_node`` in ``mode: streaming``: the simulated robot as ros2_control presents one.

A robot under ros2_control takes commands sample by sample through a standard controller
and reports its joints in real time; it cannot run "one trial per reference" and cannot
teleport back to its start. In this mode the plant behaves like such a robot, so that
``trial_runner`` (package ``ilc_qp_ros``) can be developed and tested against it:

- it follows per-sample position commands on ``<command_controller>/commands``
  (``std_msgs/Float64MultiArray``, one value per joint, as ros2_control's
  ``forward_command_controller`` takes them) and, with ``trajectory_controller`` set,
  ``trajectory_msgs/JointTrajectory`` on ``<trajectory_controller>/joint_trajectory`` (each
  point's position held from the instant ``header.stamp + time_from_start`` on; a real
  joint trajectory controller interpolates between points);
- every sample period T it runs one controller cycle at the instant t_k: the command in
  force is the last one that arrived (plus ``command_latency``) by t_k, the sample of t_k
  goes out on ``joint_states`` (position, velocity, effort = applied torque, of every joint),
  stamped t_k, and the links move under that command over [t_k, t_{k+1}); a command that
  arrives after t_k takes effect at t_{k+1};
- its state carries over from sample to sample and trial to trial
  (:class:`sim_plant.physics.StreamingPlant`, the n-link arm's
  :class:`sim_plant.arm.ArmStreamingPlant`): only a motion brings it back;
- time: with ``publish_clock`` the plant is the clock, as Gazebo is: simulated time
  advances T per sample period and is published on ``/clock`` (every node then runs with
  ``use_sim_time:=true``); ``real_time_factor`` paces it against the wall clock (0: as fast
  as possible) and ``lockstep`` makes it wait after each period for the next command (at
  most ``lockstep_timeout`` s), so a streaming client is never late, however fast the
  simulation runs. Without ``publish_clock`` the cycles run in real time on the node's clock;
- every 100 periods, and when it stops, a status ``sim_plant: streaming`` on
  ``/diagnostics``: periods run, commands taken and refused, periods in which the actuator's
  clamp acted (``saturated_cycles``: 0 means no torque past the limits was ever demanded)
  and the most it took off (``max_excess``, N m), lockstep periods that went on without a
  command.

Refused commands (wrong length, NaN/Inf, |value| above ``MAX_ABS_COMMAND``) are counted and
reported as ``sim_plant: input`` like refused references, and never applied.
"""

from __future__ import annotations

import bisect
import time
from typing import Any

import numpy as np
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64MultiArray
from trajectory_msgs.msg import JointTrajectory

from ilc_qp_ros_msgs_py import SUBSCRIBER_DEPTH, encode_joint_state, ns_to_stamp, stamp_to_ns
from ilc_qp_ros_msgs_py.scaffold import Level, publish_status

from .arm import ArmParams, ArmStreamingPlant
from .params import PlantParams
from .physics import StreamingPlant

__all__ = ["StreamingLoop", "STATUS_NAME", "MAX_ABS_COMMAND", "command_topic", "trajectory_topic"]

#: Name of the periodic DiagnosticStatus of the streaming plant.
STATUS_NAME = "sim_plant: streaming"
#: Commands with any |value| above this (rad) are refused.
MAX_ABS_COMMAND = 1e3
#: Sample periods between two streaming statuses.
STATUS_EVERY = 100


def command_topic(controller: str) -> str:
    """The forward command controller's command topic, relative: ``<controller>/commands``."""
    return f"{controller}/commands"


def trajectory_topic(controller: str) -> str:
    """The joint trajectory controller's topic, relative: ``<controller>/joint_trajectory``."""
    return f"{controller}/joint_trajectory"


class StreamingLoop:
    """The streaming robot of one ``SimPlantNode``; see the module docstring.

    Attributes:
        plant: the :class:`StreamingPlant`. t_ns: the instant of the next cycle (plant clock).
        command: the position command in force. commands: commands taken. lockstep_timeouts:
        lockstep periods that went on without a command.
    """

    def __init__(self, node: Any, params: PlantParams | ArmParams, pub_js: Any, pub_diag: Any, refuse: Any) -> None:
        self.node, self.pub_js, self.pub_diag, self._refuse = node, pub_js, pub_diag, refuse
        self.plant: StreamingPlant | ArmStreamingPlant = (
            ArmStreamingPlant(params) if isinstance(params, ArmParams) else StreamingPlant(params))
        #: the joints, in the order of commands and joint_states
        self.joints = list(params.joint_names) if isinstance(params, ArmParams) else [params.joint_name]
        self.command = np.array(params.q0, dtype=float).reshape(len(self.joints))
        self._pending: list[tuple[int, np.ndarray]] = []     # (effective instant, values), not yet in force
        self._trajectory: tuple[list[int], list[np.ndarray]] | None = None  # point instants, positions
        self.commands = 0
        self.lockstep_timeouts = 0
        self._since_cycle = 0
        T_ns = self.T_ns
        self.clock = node.create_publisher(Clock, "/clock", 1) if params.publish_clock else None
        self.t_ns = T_ns if params.publish_clock else node.get_clock().now().nanoseconds
        self._wall_last = time.monotonic()
        self._wall0, self._k0 = self._wall_last, 0
        node.create_subscription(Float64MultiArray, command_topic(params.command_controller), self._on_command,
                                 SUBSCRIBER_DEPTH)
        if params.trajectory_controller:
            node.create_subscription(JointTrajectory, trajectory_topic(params.trajectory_controller),
                                     self._on_trajectory, SUBSCRIBER_DEPTH)
        # the service timer (wall clock): real time, the cycles' instants; paced simulated time, half a
        # period's wall time; lockstep, the timeout's resolution (the commands drive the cycles)
        if not params.publish_clock:
            tick = min(0.005, params.T / 4.0)
        elif params.real_time_factor > 0.0:
            tick = params.T / params.real_time_factor / 2.0
        elif params.lockstep:
            tick = params.lockstep_timeout / 4.0
        else:
            tick = 0.0  # as fast as possible
        self._timer = node.create_timer(max(tick, 1e-4), self._tick, clock=_steady_clock())

    @property
    def params(self) -> PlantParams | ArmParams:
        return self.plant.params

    @params.setter
    def params(self, params: PlantParams | ArmParams) -> None:
        self.plant.params = params  # the same kind of plant as at start

    @property
    def T_ns(self) -> int:
        return round(self.plant.params.T * 1e9)

    # ------------------------------------------------------------------ input
    def _now_ns(self) -> int:
        """The plant clock: simulated time (the last cycle's instant) or the node's clock."""
        return self.t_ns - self.T_ns if self.params.publish_clock else self.node.get_clock().now().nanoseconds

    def _on_command(self, msg: Float64MultiArray) -> None:
        values = np.asarray(msg.data, dtype=np.float64)
        n = len(self.joints)
        if values.size != n:
            self._refuse("length", f"command with {values.size} value(s) for {n} joint{'s' if n > 1 else ''} "
                                   f"({', '.join(self.joints)})")
            return
        if not np.isfinite(values).all() or np.max(np.abs(values)) > MAX_ABS_COMMAND:
            self._refuse("implausible", f"command {values.tolist()!r} (finite, |value| <= {MAX_ABS_COMMAND:g} rad)")
            return
        self._take(self._now_ns() + round(self.params.command_latency * 1e9), values)

    def _on_trajectory(self, msg: JointTrajectory) -> None:
        missing = [name for name in self.joints if name not in msg.joint_names]
        if missing:
            self._refuse("joints", f"joint trajectory for {list(msg.joint_names)}, not {', '.join(missing)}")
            return
        cols = [list(msg.joint_names).index(name) for name in self.joints]
        start = stamp_to_ns(msg.header.stamp) or self._now_ns()
        times: list[int] = []
        positions: list[np.ndarray] = []
        for point in msg.points:
            t = start + stamp_to_ns(point.time_from_start)
            ok = len(point.positions) == len(msg.joint_names)
            values = np.asarray([point.positions[c] for c in cols], dtype=np.float64) if ok else np.zeros(0)
            if not ok or not np.isfinite(values).all() or np.max(np.abs(values)) > MAX_ABS_COMMAND \
                    or (times and t <= times[-1]):
                self._refuse("trajectory", "joint trajectory with a bad point (positions per joint, finite, "
                                           "times increasing)")
                return
            times.append(t)
            positions.append(values)
        self._trajectory = (times, positions) if times else None
        self._count_command()

    def _take(self, effective_ns: int, value: np.ndarray) -> None:
        self._pending.append((effective_ns, value))
        self._count_command()

    def _count_command(self) -> None:
        self.commands += 1
        self._since_cycle += 1
        if self.params.publish_clock and self.params.lockstep and self._paced():
            self.cycle()

    # ------------------------------------------------------------------ cycles
    def _paced(self) -> bool:
        """Whether simulated time may advance now (real_time_factor)."""
        rtf = self.params.real_time_factor
        if rtf <= 0.0:
            return True
        return time.monotonic() >= self._wall0 + (self.plant.cycles - self._k0) * self.params.T / rtf

    def _tick(self) -> None:
        P = self.params
        if not P.publish_clock:  # real time on the node's clock: every instant that has come
            now = self.node.get_clock().now().nanoseconds
            while self.t_ns <= now:
                self.cycle()
            return
        if not self._paced():
            return
        if P.lockstep and self._since_cycle == 0:
            if time.monotonic() - self._wall_last < P.lockstep_timeout:
                return
            self.lockstep_timeouts += 1
        self.cycle()

    def cycle(self) -> None:
        """One controller cycle at the instant ``t_ns``: latch, sample, move; then the next instant."""
        t = self.t_ns
        while self._pending and self._pending[0][0] <= t:
            self.command = self._pending.pop(0)[1]
        if self._trajectory is not None:
            times, positions = self._trajectory
            i = bisect.bisect_right(times, t) - 1
            if i >= 0:
                self.command = positions[i]
        if isinstance(self.plant, ArmStreamingPlant):
            y, v, u, _ = self.plant.advance(self.command)
        else:
            y, v, u, _ = (np.atleast_1d(a) for a in self.plant.advance(float(self.command[0])))
        if self.clock is not None:
            self.clock.publish(Clock(clock=ns_to_stamp(t)))
        self.pub_js.publish(encode_joint_state(t, self.joints, y, v, u))
        self.t_ns = t + self.T_ns
        self._since_cycle = 0
        self._wall_last = time.monotonic()
        if self.plant.cycles % STATUS_EVERY == 0:
            self.report()

    def report(self, level: Level = Level.OK) -> None:
        """Publish the streaming status (see the module docstring)."""
        p = self.plant
        publish_status(self.node, self.pub_diag, STATUS_NAME, "sim_plant", level,
                       f"{p.cycles} sample periods, {p.saturated_cycles} with the actuator clamped "
                       f"(by {p.max_excess:.3g} N m at most)",
                       {"cycles": p.cycles, "commands": self.commands, "saturated_cycles": p.saturated_cycles,
                        "max_excess": repr(p.max_excess),
                        "lockstep_timeouts": self.lockstep_timeouts, "time_ns": self.t_ns - self.T_ns,
                        "command": repr(self.command[0] if self.command.size == 1 else self.command.tolist())})

    def summary(self) -> str:
        p = self.plant
        return (f"{p.cycles} sample period(s) streamed, {self.commands} command(s), "
                f"{p.saturated_cycles} with the actuator clamped (by {p.max_excess:.3g} N m at most)")


def _steady_clock():
    from rclpy.clock import Clock as RclClock
    from rclpy.clock import ClockType

    return RclClock(clock_type=ClockType.STEADY_TIME)
