"""Every parameter of the simulated plant, with description, unit and range.

One frozen dataclass, :class:`PlantParams`, holds the physics (one-link robot,
actuator lag and limit), the digital controller, the trial length, noise and the
node's pacing. Each field carries metadata (description, unit, inclusive range
or allowed choices) that the node turns into ROS parameter descriptors, and
:meth:`PlantParams.validate` checks the same ranges plus the cross-parameter
conditions, raising :class:`ParameterError` naming the parameter.

The YAML format is the ROS params-file format, with flat, obvious keys::

    sim_plant_node:
      ros__parameters:
        I: 10.0        # kg m^2
        b: 1.0         # N m s/rad
        tau: 0.02      # s
        u_max: 115.0   # N m
        ...

:func:`load_yaml` / :meth:`PlantParams.from_dict` accept that file (any single
node key, or ``/**``) or the flat mapping itself, so the ILC can load the same
file as its model of the plant.

This module is ROS-free (it imports neither rclpy nor ilc_qp_ros).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from ilc_qp_ros_msgs_py.fields import FieldSpec, check_value, coerce, param, specs_of, unwrap_params_file

__all__ = [
    "CONTROLLERS",
    "INTEGRATORS",
    "MODES",
    "ParamSpec",
    "ParameterError",
    "PlantParams",
    "load_yaml",
    "param_specs",
]

#: Digital controller structures (see :mod:`sim_plant.physics` for the discrete forms).
CONTROLLERS: tuple[str, ...] = ("p_rate", "pd", "pid", "open_loop")
#: Integration methods: ``exact`` (matrix exponential, linear mechanics only),
#: ``rk4`` (fixed-step RK4 with ``substeps`` per sample), ``auto`` (exact when the
#: mechanics are linear, else rk4).
INTEGRATORS: tuple[str, ...] = ("auto", "exact", "rk4")
#: Node modes: the per-trial protocol, or a streaming robot (see the ``mode`` parameter).
MODES: tuple[str, ...] = ("trial", "streaming")

_F64_MAX = 1e12  # "unbounded" for ROS FloatingPointRange purposes


class ParameterError(ValueError):
    """A plant parameter is missing, of the wrong type, out of range or inconsistent.

    Attributes:
        name: the offending parameter (the first one, for cross-parameter checks).
    """

    def __init__(self, name: str, message: str) -> None:
        super().__init__(f"parameter '{name}': {message}")
        self.name = name


#: Metadata of one parameter (name, type, default, description, unit, range, choices, read-only).
ParamSpec = FieldSpec


def _p(default: Any, description: str, unit: str = "", low: Any = None, high: Any = None,
       choices: tuple[str, ...] = (), read_only: bool = False) -> Any:
    """A plant parameter; all may change at run time except those marked read-only."""
    return param(default, description, unit, low, high, choices, read_only)


@dataclass(frozen=True)
class PlantParams:
    """All parameters of the simulated plant; defaults are the reference scenario.

    Units are SI: rad, s, N m, kg m^2. The defaults reproduce the paper's Section VII
    situation (Eq. (46) with a first-order actuator lag whose output is limited to
    +/-115 N m, proportional control with rate feedback, T = 0.01 s, p = 100).
    """

    # one-link robot, Eq. (46): I q'' + b q' = u - gravity_torque sin(q) - friction
    I: float = _p(10.0, "link inertia about the joint axis", "kg m^2", 1e-9, _F64_MAX)
    b: float = _p(1.0, "viscous damping coefficient", "N m s/rad", 0.0, _F64_MAX)
    gravity_torque: float = _p(
        0.0, "repeating disturbance amplitude m g l: torque -m g l sin(q) acts on the link "
        "(0 disables)", "N m", 0.0, _F64_MAX)
    coulomb_friction: float = _p(
        0.0, "Coulomb friction level F_c: torque -F_c tanh(qd / friction_velocity) "
        "(0 disables)", "N m", 0.0, _F64_MAX)
    friction_velocity: float = _p(
        1e-3, "velocity scale of the smoothed Coulomb friction sign", "rad/s", 1e-9, _F64_MAX)
    # actuator
    tau: float = _p(0.02, "time constant of the first-order actuator lag tau u' = w - u",
                    "s", 1e-9, _F64_MAX)
    u_max: float = _p(115.0, "upper actuator torque limit (hard, at every instant)", "N m",
                      -_F64_MAX, _F64_MAX)
    u_min: float = _p(-115.0, "lower actuator torque limit (hard, at every instant)", "N m",
                      -_F64_MAX, _F64_MAX)
    # digital controller
    controller: str = _p("p_rate", "digital controller: p_rate (proportional + rate feedback), "
                         "pd, pid, or open_loop (w = r, the reference read as N m)", "",
                         choices=CONTROLLERS)
    Kp: float = _p(1000.0, "proportional gain", "N m/rad", 0.0, _F64_MAX)
    Kv: float = _p(0.14, "rate-feedback gain of p_rate: f = q + Kv dq/dt", "s", 0.0, _F64_MAX)
    Kd: float = _p(0.0, "derivative gain of pd and pid (on the error)", "N m s/rad", 0.0, _F64_MAX)
    Ki: float = _p(0.0, "integral gain of pid", "N m/(rad s)", 0.0, _F64_MAX)
    T: float = _p(0.01, "sample period of the digital controller (zero-order hold)", "s",
                  1e-6, 1e3)
    p: int = _p(100, "reference samples per trial, r(0..p-1); a trial lasts p T", "",
                1, 10_000_000, read_only=True)
    # integration
    substeps: int = _p(10, "integration steps per sample period (rk4 step T/substeps; "
                       "also the grid of recorded intersample values)", "", 1, 100_000)
    integrator: str = _p("auto", "integration method: auto, exact (linear mechanics only) or rk4",
                         "", choices=INTEGRATORS)
    # state at the start of every trial
    q0: float = _p(0.0, "initial position at every trial start", "rad", -_F64_MAX, _F64_MAX)
    qd0: float = _p(0.0, "initial velocity at every trial start", "rad/s", -_F64_MAX, _F64_MAX)
    u0: float = _p(0.0, "initial actuator torque at every trial start (within the limits)",
                   "N m", -_F64_MAX, _F64_MAX)
    # measurement
    noise_std: float = _p(0.0, "standard deviation of white position-measurement noise "
                          "(0 disables)", "rad", 0.0, 1e3)
    noise_seed: int = _p(0, "seed of the measurement-noise generator", "", 0, 2**31 - 1)
    # node behaviour
    real_time_factor: float = _p(
        0.0, "pace of published samples relative to plant time (1 = real time; "
        "0 = as fast as possible; streaming: the pace of simulated time with publish_clock, "
        "real time without)", "", 0.0, 1e6)
    repeat_period: float = _p(
        0.0, "if > 0, rerun the last valid reference this many wall-clock seconds after the "
        "previous trial started while no new reference arrives (0 disables)", "s", 0.0, 1e6)
    joint_name: str = _p("joint1", "joint name in sensor_msgs/JointState", "")
    joint_states_rate: float = _p(
        2000.0, "while anyone subscribes to /joint_states, publish at most this many samples per "
        "second (a trial that runs faster than real time is paced to it) and wait after each "
        "trial until every subscriber has acknowledged its samples, so that a subscriber that "
        "takes this many messages per second gets every one (0 = no limit)", "1/s", 0.0, 1e9)
    wait_for_observers: int = _p(
        0, "trial mode: hold the first trial until this many subscribers are matched on joint_states "
        "(a recorder), so that they get every sample; 0 = do not wait", "", 0, 1000)
    # streaming mode: a robot under ros2_control conventions
    mode: str = _p(
        "trial", "trial: one whole trial per reference on ilc/reference, from the reset state, and a "
        "trial record; streaming: a robot under a forward position controller, one command per "
        "sample on <command_controller>/commands, joint_states at 1/T, state kept between trials "
        "(run trial_runner against it)", "", choices=MODES, read_only=True)
    command_controller: str = _p(
        "forward_position_controller", "streaming: the forward command controller whose "
        "<name>/commands (std_msgs/Float64MultiArray, one position per joint) the plant follows",
        "", read_only=True)
    trajectory_controller: str = _p(
        "", "streaming: also follow trajectory_msgs/JointTrajectory on <name>/joint_trajectory "
        "(each point's position held from its time on); '' = off", "", read_only=True)
    publish_clock: bool = _p(
        False, "streaming: simulated time: publish it on /clock, T per sample period (run every node "
        "with use_sim_time:=true, as with Gazebo); false = the node's own clock, in real time",
        read_only=True)
    lockstep: bool = _p(
        False, "streaming with publish_clock: after each sample period wait (at most lockstep_timeout "
        "of wall-clock time) for the next command before simulated time goes on, so a streaming "
        "client is never late however fast the simulation runs")
    lockstep_timeout: float = _p(
        0.5, "streaming lockstep: longest wall-clock wait for a command before the sample period "
        "goes on with the command in force", "s", 1e-4, 60.0)
    command_latency: float = _p(
        0.0, "streaming: a command takes effect this long after it arrived (a slow link to the "
        "robot; on the plant's clock); 0 = at once", "s", 0.0, 10.0)

    # ------------------------------------------------------------------ construction

    def __post_init__(self) -> None:
        self.validate()

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, base: "PlantParams | None" = None,
                  ignore_unknown: bool = False) -> "PlantParams":
        """Build from a flat mapping or a ROS params-file mapping.

        Args:
            data: ``{"I": 10.0, ...}``, or ``{"<node>": {"ros__parameters": {...}}}``
                with exactly one node key (``/**`` included).
            base: values for keys absent from ``data`` (default: the defaults).
            ignore_unknown: accept and drop keys that are not plant parameters
                (for a shared file); by default they raise :class:`ParameterError`.

        Ints are accepted for float parameters; bools never are.
        """
        flat = _unwrap(data)
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(flat) - names)
        if unknown and not ignore_unknown:
            raise ParameterError(unknown[0], f"unknown plant parameter (known: {sorted(names)})")
        values = dataclasses.asdict(base) if base is not None else {}
        specs = param_specs()
        for key, value in flat.items():
            if key in names:
                values[key] = _coerce(specs[key], value)
        return cls(**values)

    def replace(self, **changes: Any) -> "PlantParams":
        """A validated copy with some fields changed (types coerced as in from_dict)."""
        return PlantParams.from_dict(changes, base=self)

    def to_dict(self) -> dict[str, Any]:
        """The flat mapping (the ``ros__parameters`` body of the YAML)."""
        return dataclasses.asdict(self)

    # ------------------------------------------------------------------ derived values

    @property
    def duration(self) -> float:
        """Trial length p T, s."""
        return self.p * self.T

    @property
    def linear_mechanics(self) -> bool:
        """True when neither gravity nor Coulomb friction is on (exact integration possible)."""
        return self.gravity_torque == 0.0 and self.coulomb_friction == 0.0

    @property
    def method(self) -> str:
        """The integrator actually used: ``exact`` or ``rk4``."""
        if self.integrator == "auto":
            return "exact" if self.linear_mechanics else "rk4"
        return self.integrator

    # ------------------------------------------------------------------ validation

    def validate(self) -> None:
        """Check types, ranges and cross-parameter conditions.

        Raises:
            ParameterError: naming the first offending parameter.
        """
        for name, spec in param_specs().items():
            check_value(spec, getattr(self, name), ParameterError)
        if not self.u_min < self.u_max:
            raise ParameterError("u_min", f"must be below u_max ({self.u_min} >= {self.u_max})")
        if not self.u_min <= self.u0 <= self.u_max:
            raise ParameterError(
                "u0", f"initial torque {self.u0} is outside the limits [{self.u_min}, {self.u_max}]")
        if self.integrator == "exact" and not self.linear_mechanics:
            which = "gravity_torque" if self.gravity_torque else "coulomb_friction"
            raise ParameterError(
                "integrator", f"'exact' needs linear mechanics, but {which} is nonzero; use rk4 or auto")
        if not self.joint_name.strip():
            raise ParameterError("joint_name", "must not be empty")
        if self.method == "rk4":
            # RK4 is stable for h*|lambda| < ~2.78; keep margin on the stiffest term.
            h = self.T / self.substeps
            stiff = (self.b + self.coulomb_friction / self.friction_velocity) / self.I
            if h * stiff > 2.0:
                raise ParameterError(
                    "substeps", f"rk4 step T/substeps = {h:g} s is too long for the damping/friction "
                    f"rate {stiff:g} 1/s (need h*rate <= 2); raise substeps to at least "
                    f"{math.ceil(self.T * stiff / 2.0)} or raise friction_velocity")


# ---------------------------------------------------------------------- helpers


def param_specs() -> dict[str, ParamSpec]:
    """Metadata of every parameter, in declaration order, keyed by name."""
    return specs_of(PlantParams)


def _coerce(spec: ParamSpec, value: Any) -> Any:
    """Accept YAML ints for floats and integral floats for ints; refuse everything else."""
    return coerce(spec, value, ParameterError)


def _unwrap(data: Mapping[str, Any]) -> dict[str, Any]:
    flat = unwrap_params_file(data, ParameterError)
    nested = [k for k, v in flat.items() if isinstance(v, Mapping)]
    if nested:
        raise ParameterError(nested[0], "expected a flat mapping of plant parameters, or one "
                             "'<node>: {ros__parameters: {...}}' entry")
    return flat


def load_yaml(path: str | Path, *, ignore_unknown: bool = False) -> PlantParams:
    """Load :class:`PlantParams` from a YAML file (ROS params-file or flat format)."""
    import yaml  # local import: only needed for files

    text = Path(path).read_text()
    data = yaml.safe_load(text)
    if data is None:
        data = {}
    return PlantParams.from_dict(data, ignore_unknown=ignore_unknown)
