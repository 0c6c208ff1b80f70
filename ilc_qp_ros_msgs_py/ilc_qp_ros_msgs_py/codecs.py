"""Codecs between numpy arrays and the standard messages of the topic contract.

Every ``encode_*`` builds a standard message; every ``decode_*`` checks the
message against the contract and raises :class:`ContractError` naming what is
wrong. Decoding an encoded message returns the input exactly (float64 values
travel unchanged; integers are exact below 2**53).

Layouts (``std_msgs/Float64MultiArray``, row-major, ``data_offset`` leading
elements hold integer header fields):

reference (``/ilc/reference``)
    ``data = [trial_index, r(0,0..m-1), r(1,...), ..., r(p-1,...)]``,
    ``data_offset = 1``, dims ``[("sample", p, p*m), ("channel", m, m)]``.
    r in the units of the tracked output (rad for the one-link robot).
desired trajectory (``/ilc/desired``)
    ``data = [first_sample, y*(...)]``, ``data_offset = 1``, dims as the reference;
    ``first_sample`` is the sample index of the first row (1 for y(1..p)).
per-trial record (``sim_plant/trial``)
    ``data = [reference_index, trial_seq, signals...]``, ``data_offset = 2``,
    dims ``[("signal:" + ",".join(signals), s, s*S*n), ("sample", S, S*n),
    ("joint", n, n)]`` with S = p + 1 samples k = 0..p and n joints. The label
    names the signals the record carries, in order, one of two sets:

    - ``TRIAL_SIGNALS`` (a simulated plant, which knows everything): position (rad),
      velocity (rad/s), applied torque (N m), demanded torque (N m, what the actuator
      would have produced without its limit), saturated (1.0 where the limit clamped
      during the sample interval, else 0.0);
    - ``MEASURED_SIGNALS`` (a robot: ``trial_runner`` from ``joint_states``): position,
      velocity and applied torque (the joint's effort) only. The demanded torque and
      the saturation flags are *unknown* on hardware: they are absent, never faked (no
      NaN, no copy of the applied torque); decoded, they are ``None``.
"""

from __future__ import annotations

import array
import math
from dataclasses import dataclass, field
from typing import NamedTuple, Sequence

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, MultiArrayLayout

from .errors import ContractError, ErrorKind

TRIAL_SIGNALS: tuple[str, ...] = (
    "position",
    "velocity",
    "applied_torque",
    "demanded_torque",
    "saturated",
)
#: The signals of a record measured on a robot: no demanded torque, no saturation flags.
MEASURED_SIGNALS: tuple[str, ...] = TRIAL_SIGNALS[:3]
SIGNAL_DIM_LABEL = "signal:" + ",".join(TRIAL_SIGNALS)
MEASURED_DIM_LABEL = "signal:" + ",".join(MEASURED_SIGNALS)
DIAGNOSTIC_NAME = "ilc_qp_ros: learning"
_MAX_EXACT_INT = 2**53


# --------------------------------------------------------------------------- helpers


def _as_index(value: float, what: str) -> int:
    """Check that a float header field holds a non-negative integer and return it."""
    if not math.isfinite(value):
        raise ContractError(f"{what} must be finite, got {value!r}", ErrorKind.HEADER)
    if value < 0:
        raise ContractError(f"{what} must be non-negative, got {value!r}", ErrorKind.HEADER)
    if value != math.floor(value):
        raise ContractError(f"{what} must be an integer, got {value!r}", ErrorKind.HEADER)
    if value >= _MAX_EXACT_INT:
        raise ContractError(f"{what} must be below 2**53, got {value!r}", ErrorKind.HEADER)
    return int(value)


def _check_index_in(value: int, what: str) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ContractError(f"{what} must be an int, got {type(value).__name__}", ErrorKind.VALUE)
    if not 0 <= int(value) < _MAX_EXACT_INT:
        raise ContractError(f"{what} must be in [0, 2**53), got {value}", ErrorKind.VALUE)
    return float(value)


def _finite(values: np.ndarray, what: str) -> np.ndarray:
    bad = ~np.isfinite(values)
    if bad.any():
        first = int(np.flatnonzero(bad.ravel())[0])
        raise ContractError(
            f"{what} holds {int(bad.sum())} non-finite value(s); first at flat index {first}: "
            f"{values.ravel()[first]!r}",
            ErrorKind.NON_FINITE,
        )
    return values


def _layout(dims: Sequence[tuple[str, int]], offset: int) -> MultiArrayLayout:
    sizes = [int(s) for _, s in dims]
    strides = [math.prod(sizes[i:]) for i in range(len(sizes))]
    return MultiArrayLayout(
        dim=[
            MultiArrayDimension(label=label, size=size, stride=stride)
            for (label, _), size, stride in zip(dims, sizes, strides, strict=True)
        ],
        data_offset=offset,
    )


def _check_layout(
    msg: Float64MultiArray, what: str, labels: Sequence[str], offset: int
) -> tuple[np.ndarray, tuple[int, ...]]:
    """Validate a Float64MultiArray layout; return (all data, dim sizes)."""
    if not isinstance(msg, Float64MultiArray):
        raise ContractError(f"{what}: expected std_msgs/Float64MultiArray, got {type(msg).__name__}", ErrorKind.TYPE)
    dims = list(msg.layout.dim)
    if not dims and len(msg.data) == 0:
        raise ContractError(f"{what}: empty message (no layout, no data)", ErrorKind.EMPTY)
    got = [d.label for d in dims]
    if got != list(labels):
        raise ContractError(f"{what}: layout dims must be labelled {list(labels)}, got {got}")
    if msg.layout.data_offset != offset:
        raise ContractError(
            f"{what}: layout.data_offset must be {offset}, got {msg.layout.data_offset}"
        )
    sizes = tuple(int(d.size) for d in dims)
    for i, d in enumerate(dims):
        expect = math.prod(sizes[i:])
        if d.stride != expect:
            raise ContractError(
                f"{what}: dim '{d.label}' stride must be {expect}, got {d.stride}"
            )
    if any(s == 0 for s in sizes):
        raise ContractError(f"{what}: empty dimension in sizes {sizes}", ErrorKind.LENGTH)
    data = np.asarray(msg.data, dtype=np.float64)
    expect_len = offset + math.prod(sizes)
    if data.size != expect_len:
        raise ContractError(
            f"{what}: data length must be {expect_len} (offset {offset} + {'x'.join(map(str, sizes))}),"
            f" got {data.size}",
            ErrorKind.LENGTH,
        )
    return data, sizes


# --------------------------------------------------------------------------- reference


class Reference(NamedTuple):
    """A decoded reference: the trial it is meant for and r, time-major ``(p*m,)``."""

    trial_index: int
    values: np.ndarray
    channels: int = 1

    @property
    def samples(self) -> int:
        return self.values.size // self.channels


def _encode_samples(first: int, values: np.ndarray, channels: int, what: str) -> Float64MultiArray:
    head = _check_index_in(first, f"{what} header")
    arr = np.asarray(values, dtype=np.float64).ravel()
    if channels < 1 or arr.size == 0 or arr.size % channels:
        raise ContractError(
            f"{what}: {arr.size} values do not fill whole samples of {channels} channel(s)", ErrorKind.VALUE
        )
    _finite(arr, what)
    p = arr.size // channels
    msg = Float64MultiArray()
    msg.layout = _layout((("sample", p), ("channel", channels)), 1)
    # an array.array('d') is taken as it is by the message's setter (a list is checked value
    # by value in Python: interpreted work per sample on the loop's hot path)
    msg.data = array.array("d", np.concatenate(([float(head)], arr)).tobytes())
    return msg


def _decode_samples(
    msg: Float64MultiArray, what: str, header: str, samples: int | None, channels: int | None
) -> Reference:
    data, (p, m) = _check_layout(msg, what, ("sample", "channel"), 1)
    index = _as_index(float(data[0]), f"{what}: {header}")
    if samples is not None and p != samples:
        raise ContractError(f"{what}: expected {samples} samples, got {p}", ErrorKind.LENGTH)
    if channels is not None and m != channels:
        raise ContractError(f"{what}: expected {channels} channel(s), got {m}", ErrorKind.LENGTH)
    return Reference(index, _finite(data[1:].copy(), f"{what} values"), m)


def encode_reference(trial_index: int, values: np.ndarray, channels: int = 1) -> Float64MultiArray:
    """Encode the reference r for trial ``trial_index``.

    Args:
        trial_index: the trial this reference is meant for (>= 0).
        values: r(0..p-1), shape ``(p,)`` or time-major ``(p*m,)`` / ``(p, m)``.
        channels: m, the number of reference channels.
    """
    return _encode_samples(trial_index, values, channels, "reference")


def decode_reference(
    msg: Float64MultiArray, samples: int | None = None, channels: int | None = None
) -> Reference:
    """Decode and check a reference; optionally require ``samples`` and ``channels``."""
    return _decode_samples(msg, "reference", "trial index", samples, channels)


def encode_desired(values: np.ndarray, first_sample: int = 1, channels: int = 1) -> Float64MultiArray:
    """Encode the desired output y*(first_sample ..), shape ``(p*ny,)`` time-major."""
    return _encode_samples(first_sample, values, channels, "desired trajectory")


def decode_desired(
    msg: Float64MultiArray, samples: int | None = None, channels: int | None = None
) -> Reference:
    """Decode the desired trajectory; ``trial_index`` holds the first sample index."""
    return _decode_samples(msg, "desired trajectory", "first sample index", samples, channels)


# --------------------------------------------------------------------------- trial record


@dataclass(frozen=True, eq=False)
class TrialRecord:
    """One complete trial as measured by the plant.

    Every signal has shape ``(S, n)``: samples k = 0..p (S = p + 1, k = 0 is the
    reset state) by n joints.

    Attributes:
        reference_index: trial index of the reference that produced this trial.
        trial_seq: the plant's own running count of trials (repeats included).
        position: rad. velocity: rad/s. applied_torque: N m, what the actuator
        delivered. demanded_torque: N m, what it would have delivered without
        its limit, or None where unknown (a robot). saturated: bool, the limit
        clamped during the sample interval, or None where unknown.
    """

    reference_index: int
    trial_seq: int
    position: np.ndarray
    velocity: np.ndarray
    applied_torque: np.ndarray
    demanded_torque: np.ndarray | None = None
    saturated: np.ndarray | None = None

    @property
    def samples(self) -> int:
        return self.position.shape[0]

    @property
    def joints(self) -> int:
        return self.position.shape[1]

    @property
    def measured_only(self) -> bool:
        """True for a robot's record: no demanded torque, no saturation flags (``MEASURED_SIGNALS``)."""
        return self.demanded_torque is None

    @property
    def signal_names(self) -> tuple[str, ...]:
        return MEASURED_SIGNALS if self.measured_only else TRIAL_SIGNALS

    def signals(self) -> tuple[np.ndarray, ...]:
        return tuple(getattr(self, name) for name in self.signal_names)


def _as_2d(a: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2 or arr.size == 0:
        raise ContractError(f"trial record: {name} must have shape (samples,) or (samples, joints)", ErrorKind.VALUE)
    return arr


def encode_trial_record(record: TrialRecord) -> Float64MultiArray:
    """Encode one trial as a single atomic message (layout in the module docstring)."""
    head = [
        _check_index_in(record.reference_index, "trial record: reference index"),
        _check_index_in(record.trial_seq, "trial record: trial_seq"),
    ]
    if (record.demanded_torque is None) != (record.saturated is None):
        raise ContractError("trial record: demanded torque and saturated flags are both known or both unknown",
                            ErrorKind.VALUE)
    names = record.signal_names
    arrays = [_as_2d(getattr(record, n), n) for n in names]
    shape = arrays[0].shape
    for name, a in zip(names, arrays, strict=True):
        if a.shape != shape:
            raise ContractError(f"trial record: {name} has shape {a.shape}, position {shape}", ErrorKind.VALUE)
        _finite(a, f"trial record {name}")
    label = MEASURED_DIM_LABEL if record.measured_only else SIGNAL_DIM_LABEL
    msg = Float64MultiArray()
    msg.layout = _layout(((label, len(names)), ("sample", shape[0]), ("joint", shape[1])), 2)
    msg.data = np.concatenate([np.asarray(head)] + [a.ravel() for a in arrays]).tolist()
    return msg


def decode_trial_record(
    msg: Float64MultiArray, samples: int | None = None, joints: int | None = None
) -> TrialRecord:
    """Decode and check a per-trial record (either signal set); optionally require S samples, n joints."""
    label = msg.layout.dim[0].label if isinstance(msg, Float64MultiArray) and msg.layout.dim else SIGNAL_DIM_LABEL
    label = MEASURED_DIM_LABEL if label == MEASURED_DIM_LABEL else SIGNAL_DIM_LABEL
    names = MEASURED_SIGNALS if label == MEASURED_DIM_LABEL else TRIAL_SIGNALS
    data, (nsig, s, n) = _check_layout(msg, "trial record", (label, "sample", "joint"), 2)
    if nsig != len(names):
        raise ContractError(f"trial record: expected {len(names)} signals, got {nsig}", ErrorKind.LENGTH)
    if samples is not None and s != samples:
        raise ContractError(f"trial record: expected {samples} samples, got {s}", ErrorKind.LENGTH)
    if joints is not None and n != joints:
        raise ContractError(f"trial record: expected {joints} joint(s), got {n}", ErrorKind.LENGTH)
    ref = _as_index(float(data[0]), "trial record: reference index")
    seq = _as_index(float(data[1]), "trial record: trial_seq")
    body = _finite(data[2:], "trial record values").reshape(nsig, s, n)
    if names == MEASURED_SIGNALS:
        return TrialRecord(ref, seq, body[0].copy(), body[1].copy(), body[2].copy())
    sat = body[4]
    if not np.all((sat == 0.0) | (sat == 1.0)):
        raise ContractError("trial record: saturated flags must be 0.0 or 1.0", ErrorKind.FLAGS)
    return TrialRecord(ref, seq, body[0].copy(), body[1].copy(), body[2].copy(), body[3].copy(), sat == 1.0)


# --------------------------------------------------------------------------- joint state


class JointSample(NamedTuple):
    """One decoded ``sensor_msgs/JointState``: stamp in ns and per-joint arrays."""

    stamp_ns: int
    names: tuple[str, ...]
    position: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray


def stamp_to_ns(stamp: Time) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(ns: int) -> Time:
    if ns < 0:
        raise ContractError(f"stamp must be non-negative, got {ns} ns", ErrorKind.VALUE)
    return Time(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


def encode_joint_state(
    stamp_ns: int,
    names: Sequence[str],
    position: np.ndarray | Sequence[float],
    velocity: np.ndarray | Sequence[float],
    effort: np.ndarray | Sequence[float],
    frame_id: str = "",
) -> JointState:
    """One sample: position (rad), velocity (rad/s), effort = applied torque (N m)."""
    arrays = [np.atleast_1d(np.asarray(a, dtype=np.float64)) for a in (position, velocity, effort)]
    if any(a.shape != (len(names),) for a in arrays):
        raise ContractError(
            f"joint state: position/velocity/effort must each have {len(names)} entries, "
            f"got {[a.shape for a in arrays]}",
            ErrorKind.VALUE,
        )
    for label, a in zip(("position", "velocity", "effort"), arrays, strict=True):
        _finite(a, f"joint state {label}")
    msg = JointState()
    msg.header.stamp = ns_to_stamp(int(stamp_ns))
    msg.header.frame_id = frame_id
    msg.name = list(names)
    msg.position, msg.velocity, msg.effort = (a.tolist() for a in arrays)
    return msg


def decode_joint_state(msg: JointState) -> JointSample:
    """Decode and check one joint-state sample (all three arrays required)."""
    if not isinstance(msg, JointState):
        raise ContractError(f"joint state: expected sensor_msgs/JointState, got {type(msg).__name__}", ErrorKind.TYPE)
    n = len(msg.name)
    arrays = []
    for label in ("position", "velocity", "effort"):
        a = np.asarray(getattr(msg, label), dtype=np.float64)
        if a.shape != (n,):
            raise ContractError(f"joint state: {label} has {a.size} entries for {n} joint name(s)", ErrorKind.LENGTH)
        arrays.append(_finite(a, f"joint state {label}"))
    if n == 0:
        raise ContractError("joint state: no joints", ErrorKind.EMPTY)
    return JointSample(stamp_to_ns(msg.header.stamp), tuple(msg.name), *arrays)


# --------------------------------------------------------------------------- diagnostics


@dataclass(frozen=True)
class TrialDiagnostics:
    """Per-trial ILC diagnostics, published as one ``DiagnosticStatus``.

    Attributes:
        trial: index of the trial measured. rms_error: RMS of the error at the
        kept (non-deleted) samples, rad. rms_error_all: RMS over all samples,
        rad. max_abs_torque / max_abs_torque_demand: N m, applied / demanded
        (NaN: the record carried no demanded torque, ``MEASURED_SIGNALS``).
        saturated_samples: samples where the actuator limit clamped (-1: unknown,
        the record carried no saturation flags).
        qp_status: solver status text. qp_iterations, qp_solve_ms: solver
        effort. level: 0 OK, 1 WARN, 2 ERROR. message: one-line summary.
        extra: further string key/values.
    """

    trial: int
    rms_error: float
    rms_error_all: float
    max_abs_torque: float
    max_abs_torque_demand: float
    saturated_samples: int
    qp_status: str
    qp_iterations: int
    qp_solve_ms: float
    level: int = 0
    message: str = ""
    extra: dict[str, str] = field(default_factory=dict)


_INT_FIELDS = ("trial", "saturated_samples", "qp_iterations")
_FLOAT_FIELDS = ("rms_error", "rms_error_all", "max_abs_torque", "max_abs_torque_demand", "qp_solve_ms")


def encode_diagnostics(diag: TrialDiagnostics, stamp_ns: int, hardware_id: str = "ilc") -> DiagnosticArray:
    """Encode per-trial diagnostics; floats as ``repr`` so they decode exactly."""
    if diag.level not in (0, 1, 2, 3):
        raise ContractError(f"diagnostics: level must be 0..3, got {diag.level}", ErrorKind.VALUE)
    values = [KeyValue(key=k, value=str(int(getattr(diag, k)))) for k in _INT_FIELDS]
    values += [KeyValue(key=k, value=repr(float(getattr(diag, k)))) for k in _FLOAT_FIELDS]
    values.append(KeyValue(key="qp_status", value=diag.qp_status))
    for k, v in diag.extra.items():
        if k in _INT_FIELDS or k in _FLOAT_FIELDS or k == "qp_status":
            raise ContractError(f"diagnostics: extra key '{k}' shadows a field", ErrorKind.VALUE)
        values.append(KeyValue(key=str(k), value=str(v)))
    status = DiagnosticStatus(
        level=bytes([diag.level]), name=DIAGNOSTIC_NAME, message=diag.message,
        hardware_id=hardware_id, values=values,
    )
    msg = DiagnosticArray(status=[status])
    msg.header.stamp = ns_to_stamp(int(stamp_ns))
    return msg


def decode_diagnostics(msg: DiagnosticArray) -> TrialDiagnostics:
    """Find the ILC status in a DiagnosticArray and decode it."""
    if not isinstance(msg, DiagnosticArray):
        raise ContractError(f"diagnostics: expected DiagnosticArray, got {type(msg).__name__}", ErrorKind.TYPE)
    found = [s for s in msg.status if s.name == DIAGNOSTIC_NAME]
    if not found:
        raise ContractError(f"diagnostics: no status named '{DIAGNOSTIC_NAME}'", ErrorKind.EMPTY)
    status = found[0]
    kv = {v.key: v.value for v in status.values}
    out: dict[str, object] = {}
    try:
        for k in _INT_FIELDS:
            out[k] = int(kv.pop(k))
        for k in _FLOAT_FIELDS:
            out[k] = float(kv.pop(k))
        out["qp_status"] = kv.pop("qp_status")
    except KeyError as exc:
        raise ContractError(f"diagnostics: missing key {exc.args[0]!r}", ErrorKind.LAYOUT) from None
    except ValueError as exc:
        raise ContractError(f"diagnostics: bad value: {exc}", ErrorKind.VALUE) from None
    level = status.level
    level = level[0] if isinstance(level, (bytes, bytearray)) else int(level)
    return TrialDiagnostics(level=level, message=status.message, extra=kv, **out)  # type: ignore[arg-type]
