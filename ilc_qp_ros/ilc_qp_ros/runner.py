"""What ``trial_runner`` decides, without ROS: limits, homing, sampling by stamps, timing.

``trial_runner`` (:mod:`ilc_qp_ros.runner_node`) executes each ILC reference on a robot that
follows the ros2_control conventions. Its decisions live here, so they are tested on their own:

- :class:`JointLimits` and :func:`limit_specs`: the robot's limits, one set per joint, as
  ros2_control's ``joint_limits`` parameters name them (``joint_limits.<joint>.has_position_limits``,
  ``min_position``, ``max_position``, ``has_velocity_limits``, ``max_velocity``,
  ``has_acceleration_limits``, ``max_acceleration``, ``has_jerk_limits``, ``max_jerk``,
  ``has_effort_limits``, ``max_effort``);
- :func:`check_reference`: every sample of a reference against those limits before a single
  sample is streamed (the last guard against a wrong or rogue publisher: the DDS of these
  wheels has no security plugins, so any node in the domain may publish a reference);
- :func:`homing_motion`: a smooth (minimum-jerk) motion of the command from where it is to the
  trial's initial position, at most ``speed`` times the velocity, acceleration and jerk limits;
- :class:`AtRest`: "the robot is at rest at the initial state within a tolerance", over a
  number of consecutive samples;
- :func:`sample_at`: the joint states at the sample instants t_0 + k T, by their stamps;
- :class:`CommandTiming`: when each command went out against its deadline, and the jitter.

Timing rule: the command for the instant t_k (the robot's controller cycle k) is published as
soon as the joint state of cycle k-1 arrives, and at the latest at its *deadline* t_k - d T
(``command_deadline`` d, 1/2 by default). A command published by its deadline and delivered
up to d T later is still in force at t_k, so the record is consistent; a command published
after its deadline may have been applied a period late, and the trial's record is not
published. (A link known to deliver faster may use a smaller d.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, Mapping, Sequence

import numpy as np

from ilc_qp_ros_msgs_py.fields import FieldSpec, param, specs_of

__all__ = ["JointLimits", "RunnerSettings", "limit_specs", "limits_from_values", "check_reference",
           "homing_motion", "AtRest", "sample_at", "CommandTiming", "SettingsError"]


class SettingsError(ValueError):
    """A runner parameter is missing, of the wrong type, out of range or inconsistent."""

    def __init__(self, name: str, message: str) -> None:
        super().__init__(f"parameter '{name}': {message}")
        self.name = name


@dataclass(frozen=True)
class JointLimits:
    """One joint's limits, named as ros2_control's ``joint_limits`` (rad, rad/s, rad/s^2, rad/s^3, N m)."""

    has_position_limits: bool = param(False, "check positions against min_position and max_position")
    min_position: float = param(0.0, "lowest position", "rad", -1e9, 1e9)
    max_position: float = param(0.0, "highest position", "rad", -1e9, 1e9)
    has_velocity_limits: bool = param(False, "check velocities against max_velocity")
    max_velocity: float = param(0.0, "largest |velocity|", "rad/s", 0.0, 1e9)
    has_acceleration_limits: bool = param(False, "check accelerations against max_acceleration")
    max_acceleration: float = param(0.0, "largest |acceleration|", "rad/s^2", 0.0, 1e12)
    has_jerk_limits: bool = param(False, "check jerks against max_jerk")
    max_jerk: float = param(0.0, "largest |jerk|", "rad/s^3", 0.0, 1e15)
    has_effort_limits: bool = param(False, "report measured efforts beyond max_effort")
    max_effort: float = param(0.0, "largest |effort|", "N m", 0.0, 1e12)


def limit_specs(joint: str) -> dict[str, FieldSpec]:
    """The :class:`JointLimits` parameters of one joint: ``joint_limits.<joint>.<name>``."""
    return {f"joint_limits.{joint}.{name}": replace(spec, name=f"joint_limits.{joint}.{name}")
            for name, spec in specs_of(JointLimits).items()}


def limits_from_values(joint: str, values: Mapping[str, Any]) -> JointLimits:
    """The limits of ``joint`` from declared parameter values (keys as :func:`limit_specs` names them)."""
    out = JointLimits(**{spec.field: values[name] for name, spec in limit_specs(joint).items()})
    if out.has_position_limits and not out.min_position < out.max_position:
        raise SettingsError(f"joint_limits.{joint}.min_position",
                            f"must be below max_position ({out.min_position} >= {out.max_position})")
    for flag, value in (("velocity", out.max_velocity), ("acceleration", out.max_acceleration),
                        ("jerk", out.max_jerk), ("effort", out.max_effort)):
        if getattr(out, f"has_{flag}_limits") and not value > 0.0:
            raise SettingsError(f"joint_limits.{joint}.max_{flag}", f"must be > 0 when has_{flag}_limits is true")
    return out


@dataclass(frozen=True)
class RunnerSettings:
    """The parameters of ``trial_runner`` (besides ``joint_limits.<joint>.*``)."""

    joints: tuple[str, ...] = param(("joint1",), "the joints of the reference's channels, in order, as "
                                                 "joint_states names them")
    home: tuple[float, ...] = param((0.0,), "the trial's initial position per joint (the ILC model's q0)", "rad")
    sample_time: float = param(0.01, "T: one reference sample per controller cycle of this period (the ILC "
                                     "model's T)", "s", 1e-5, 10.0)
    command_interface: str = param("forward", "forward: one std_msgs/Float64MultiArray per sample on "
                                              "<controller>/commands; trajectory: one trajectory_msgs/"
                                              "JointTrajectory per motion on <controller>/joint_trajectory",
                                   choices=("forward", "trajectory"))
    controller: str = param("forward_position_controller", "the ros2_control controller that takes the commands")
    homing_speed: float = param(0.5, "the homing motion uses at most this share of each velocity, "
                                     "acceleration and jerk limit", "", 0.01, 1.0)
    homing_min_duration: float = param(0.2, "shortest homing motion", "s", 0.0, 600.0)
    position_tolerance: float = param(1e-4, "at rest: |position - home| at most this", "rad", 0.0, 10.0)
    velocity_tolerance: float = param(1e-3, "at rest: |velocity| at most this", "rad/s", 0.0, 100.0)
    settle_samples: int = param(10, "at rest for this many consecutive samples before a trial starts", "", 1,
                                1_000_000)
    settle_timeout: float = param(10.0, "report (WARN) a robot not at rest this long after homing; it keeps "
                                        "waiting", "s", 0.0, 1e6)
    stamp_tolerance: float = param(0.25, "a joint state is the sample of instant t_k when its stamp is within "
                                         "this share of T of t_k", "", 1e-6, 0.5)
    command_deadline: float = param(0.5, "a command must go out at least this share of T before its cycle "
                                         "(room for its delivery); a trial with a later one gives no record", "",
                                    0.0, 1.0)
    trajectory_lead: float = param(0.1, "command_interface trajectory: a motion's first point is this long "
                                        "after it is sent (room for the message to arrive)", "s", 0.0, 60.0)

    @classmethod
    def specs(cls) -> dict[str, FieldSpec]:
        return specs_of(cls)

    def validate(self) -> None:
        if not self.joints or any(not j.strip() for j in self.joints) or len(set(self.joints)) != len(self.joints):
            raise SettingsError("joints", f"must name one or more distinct joints, got {list(self.joints)}")
        if len(self.home) != len(self.joints):
            raise SettingsError("home", f"one position per joint: {len(self.joints)} joint(s), "
                                        f"{len(self.home)} value(s)")


def check_reference(r: np.ndarray, home: Sequence[float] | np.ndarray, T: float, joints: Sequence[str],
                    limits: Sequence[JointLimits]) -> str:
    """'' if the commands r(0..p-1) keep every joint's limits, else why not (joint, sample, value, limit).

    Args:
        r: ``(p, n)`` position commands, rad, one column per joint.
        home: the position before r(0) (the robot is at rest there): r(-1) = r(-2) = r(-3) = home.

    Checked for each joint with the flag set: min_position <= r(k) <= max_position; the
    change per sample |r(k) - r(k-1)| <= max_velocity T; |second difference| <=
    max_acceleration T^2; |third difference| <= max_jerk T^3; the first sample against
    the home position (a jump there is a change per sample like any other).
    """
    r = np.asarray(r, dtype=float)
    for j, (name, lim) in enumerate(zip(joints, limits, strict=True)):
        x = np.concatenate((np.full(3, float(home[j])), r[:, j]))
        checks = []
        if lim.has_position_limits:
            checks.append(("position", x[3:], lim.min_position, lim.max_position, "rad", 0))
        for order, (flag, bound, unit) in enumerate(
                (("velocity", lim.max_velocity, "rad/s"), ("acceleration", lim.max_acceleration, "rad/s^2"),
                 ("jerk", lim.max_jerk, "rad/s^3")), start=1):
            if getattr(lim, f"has_{flag}_limits"):
                d = np.diff(x, n=order)[3 - order:] / T**order
                checks.append((flag, d, -bound, bound, unit, order))
        for what, values, lo, hi, unit, order in checks:
            bad = np.flatnonzero((values < lo) | (values > hi))
            if bad.size:
                k = int(bad[0])
                scope = "" if not order else f" (change from {'the home position' if k == 0 else f'r({k - 1})'})"
                return (f"joint {name}: sample r({k}) = {r[k, j]:.6g} rad gives {what} {values[k]:.6g} {unit}"
                        f"{scope}, outside [{lo:.6g}, {hi:.6g}] {unit} ({bad.size} sample(s) out of limits)")
    return ""


def homing_motion(start: Sequence[float] | np.ndarray, home: Sequence[float] | np.ndarray, T: float,
                  limits: Sequence[JointLimits], speed: float, min_duration: float = 0.0) -> np.ndarray:
    """Position commands, one per sample period, from ``start`` to ``home``: ``(K, n)``, last row ``home``.

    A minimum-jerk motion, x(s) = a + (b - a)(10 s^3 - 15 s^4 + 6 s^5), s = t / D, whose
    duration D keeps every joint within ``speed`` times its velocity (peak 1.875 |b - a| / D),
    acceleration (peak 5.774 |b - a| / D^2) and jerk (peak 60 |b - a| / D^3) limits, and at
    least ``min_duration`` (a joint without those limits moves in that time). The positions
    stay between start and home, so within the position limits when both are.
    """
    a, b = np.asarray(start, dtype=float), np.asarray(home, dtype=float)
    delta = np.abs(b - a)
    D = float(min_duration)
    for d, lim in zip(delta, limits, strict=True):
        if d == 0.0:
            continue
        if lim.has_velocity_limits:
            D = max(D, 1.875 * d / (speed * lim.max_velocity))
        if lim.has_acceleration_limits:
            D = max(D, math.sqrt(5.7735 * d / (speed * lim.max_acceleration)))
        if lim.has_jerk_limits:
            D = max(D, (60.0 * d / (speed * lim.max_jerk)) ** (1.0 / 3.0))
    K = max(1, math.ceil(D / T - 1e-9)) if delta.max(initial=0.0) > 0.0 else 1
    s = np.arange(1, K + 1) / K
    blend = 10 * s**3 - 15 * s**4 + 6 * s**5
    out = a[None, :] + (b - a)[None, :] * blend[:, None]
    out[-1] = b
    return out


@dataclass
class AtRest:
    """Consecutive samples at rest at ``home`` (|position - home| <= tol, |velocity| <= tol)."""

    home: np.ndarray
    position_tolerance: float
    velocity_tolerance: float
    needed: int
    count: int = 0
    worst: tuple[float, float] = (math.inf, math.inf)

    def update(self, position: np.ndarray, velocity: np.ndarray) -> bool:
        """Add one sample; True once ``needed`` consecutive samples were at rest."""
        dq = float(np.max(np.abs(position - self.home)))
        dv = float(np.max(np.abs(velocity)))
        self.worst = (dq, dv)
        self.count = self.count + 1 if dq <= self.position_tolerance and dv <= self.velocity_tolerance else 0
        return self.count >= self.needed

    def reset(self) -> None:
        self.count = 0


def sample_at(stamps: np.ndarray, instants: np.ndarray, tolerance_ns: float) -> tuple[np.ndarray, np.ndarray]:
    """For each instant, the index of the sample whose stamp is nearest, and that distance.

    Args:
        stamps: sorted sample stamps, ns. instants: the sample instants t_0 + k T, ns.

    Returns:
        (index per instant, -1 where no stamp lies within ``tolerance_ns``; |stamp - instant| in ns,
        NaN where none).
    """
    stamps = np.asarray(stamps, dtype=np.int64)
    instants = np.asarray(instants, dtype=np.int64)
    idx = np.full(instants.shape, -1, dtype=np.int64)
    off = np.full(instants.shape, np.nan)
    if stamps.size == 0:
        return idx, off
    pos = np.searchsorted(stamps, instants)
    for i, (t, p) in enumerate(zip(instants, pos, strict=True)):
        best, dist = -1, math.inf
        for c in (p - 1, p):
            if 0 <= c < stamps.size and abs(int(stamps[c]) - int(t)) < dist:
                best, dist = int(c), abs(int(stamps[c]) - int(t))
        if dist <= tolerance_ns:
            idx[i], off[i] = best, dist
    return idx, off


@dataclass
class CommandTiming:
    """When the commands of one trial went out (ROS time, ns), against their instants t_k.

    Attributes:
        instants, published: per command sent, the instant t_k it is for and when it went out.
    """

    T_ns: int
    deadline: float = 0.5
    instants: list[int] = field(default_factory=list)
    published: list[int] = field(default_factory=list)

    def add(self, instant_ns: int, published_ns: int) -> None:
        self.instants.append(int(instant_ns))
        self.published.append(int(published_ns))

    def late(self) -> list[int]:
        """Commands published after their deadline t_k - deadline T."""
        margin = round(self.deadline * self.T_ns)
        return [k for k, (t, p) in enumerate(zip(self.instants, self.published, strict=True)) if p > t - margin]

    def summary(self) -> dict[str, float]:
        """Lead of each command before its instant (ms: min, mean) and jitter of the publication period (ms)."""
        if not self.published:
            return {"commands": 0}
        lead = (np.asarray(self.instants) - np.asarray(self.published)) * 1e-6
        period = np.diff(np.asarray(self.published)) * 1e-6
        jitter = np.abs(period - self.T_ns * 1e-6) if period.size else np.zeros(1)
        return {"commands": len(self.published), "lead_min_ms": float(lead.min()), "lead_mean_ms": float(lead.mean()),
                "period_jitter_max_ms": float(jitter.max()), "period_jitter_rms_ms": float(np.sqrt(np.mean(jitter**2))),
                "late_commands": len(self.late())}
