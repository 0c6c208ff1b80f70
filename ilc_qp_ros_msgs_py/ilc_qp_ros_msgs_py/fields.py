"""One way to declare a node's parameters as data: frozen dataclass fields with metadata.

Pure Python (no rclpy), so ROS-free settings modules (``sim_plant.params``,
``ilc_qp_ros.settings``) use it as well as the nodes. Each field carries a
:class:`FieldSpec` (description, unit, inclusive range or choices, read-only); the
nodes turn it into a ``ParameterDescriptor`` (:func:`ilc_qp_ros_msgs_py.scaffold.descriptor`)
and ``--help`` lines, and :func:`check_value` checks the same things, raising the
caller's error type that names the parameter.

ROS parameter names are the field names with ``__`` written as ``.`` (a nested YAML
key ``trajectory: {kind: ...}`` is the parameter ``trajectory.kind``).
"""

from __future__ import annotations

import builtins
import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Callable, Mapping

__all__ = ["FieldSpec", "param", "specs_of", "ros_name", "check_value", "coerce", "unwrap_params_file"]

_META = "ilc_qp_ros.spec"


@dataclass(frozen=True)
class FieldSpec:
    """Metadata of one parameter.

    Attributes:
        name: the ROS parameter name (``trajectory.kind``). field: the dataclass field name.
        type: ``float``, ``int``, ``bool``, ``str``, or ``tuple`` for an array parameter
            (``tuple[str, ...]`` or ``tuple[float, ...]`` in the dataclass). default: its
            default value. item: the element type of an array (``str`` or ``float``), else None.
        per_joint: a ``float`` or ``str`` parameter that may also be given as a list, one entry
            per joint (``float | tuple[float, ...]`` in the dataclass): one value for every
            joint, or a list; the ROS parameter is dynamically typed (a double or a double
            array). Each entry is checked as the single value is.
        description: one line. unit: SI unit text ("" if dimensionless).
        low / high: inclusive range of a number (None: unbounded; a float whose default
            is NaN means "take it from elsewhere" and has no range).
        choices: the allowed strings (empty: free text).
        read_only: fixed once the node has started (``ros2 param set`` is refused).
    """

    name: str
    field: str
    type: builtins.type[Any]
    default: Any
    description: str
    unit: str = ""
    low: float | int | None = None
    high: float | int | None = None
    choices: tuple[str, ...] = ()
    read_only: bool = True
    item: builtins.type[Any] | None = None  # (``type`` is the field above in this scope)
    per_joint: bool = False

    @property
    def text(self) -> str:
        """The description with its unit, as shown by ``--help`` and ROS tools."""
        return self.description + (f" [{self.unit}]" if self.unit else "")


def param(default: Any, description: str, unit: str = "", low: Any = None, high: Any = None,
          choices: tuple[str, ...] = (), read_only: bool = True) -> Any:
    """A dataclass field declaring one parameter (see :class:`FieldSpec`)."""
    return dataclasses.field(default=default, metadata={_META: dict(
        description=description, unit=unit, low=low, high=high, choices=tuple(choices), read_only=read_only)})


def ros_name(field_name: str) -> str:
    return field_name.replace("__", ".")


_TYPES: dict[str, tuple[type, type | None]] = {
    "float": (float, None), "int": (int, None), "str": (str, None), "bool": (bool, None),
    "tuple[str, ...]": (tuple, str), "tuple[float, ...]": (tuple, float),
    "float | tuple[float, ...]": (float, float), "str | tuple[str, ...]": (str, str)}


def specs_of(cls: type) -> dict[str, FieldSpec]:
    """The :class:`FieldSpec` of every declared field of ``cls``, keyed by ROS name, in order."""
    out: dict[str, FieldSpec] = {}
    for f in dataclasses.fields(cls):
        md = f.metadata.get(_META)
        if md is None:
            continue
        typ, item = _TYPES[f.type] if isinstance(f.type, str) else (f.type, None)
        per_joint = typ is not tuple and item is not None
        out[ros_name(f.name)] = FieldSpec(ros_name(f.name), f.name, typ, f.default, item=None if per_joint else item,
                                          per_joint=per_joint, **md)
    return out


def check_value(spec: FieldSpec, value: Any, error: Callable[[str, str], Exception]) -> None:
    """Raise ``error(name, why)`` unless ``value`` has the spec's type and lies in its range/choices."""
    if spec.per_joint and isinstance(value, (tuple, list)):
        if not value:
            raise error(spec.name, f"must be a {spec.type.__name__} or a non-empty list of them (one per joint)")
        for j, v in enumerate(value):
            def entry(name: str, why: str, j: int = j) -> Exception:
                return error(name, f"entry {j}: {why}")

            check_value(spec, v, entry)
        return
    if spec.type is bool:
        if not isinstance(value, bool):
            raise error(spec.name, f"must be true or false, got {value!r}")
        return
    if spec.type is tuple:
        item = spec.item
        assert item is not None  # specs_of gives every array its element type
        if not isinstance(value, (tuple, list)):
            raise error(spec.name, f"must be a list of {item.__name__}, got {type(value).__name__} {value!r}")
        for v in value:
            if isinstance(v, bool) or not isinstance(v, item):
                raise error(spec.name, f"must be a list of {item.__name__}, got {v!r} in {list(value)!r}")
            if item is float and not math.isfinite(v):
                raise error(spec.name, f"must hold finite numbers, got {v!r}")
        return
    if isinstance(value, bool) or not isinstance(value, spec.type):
        if spec.per_joint:  # a dynamically typed ROS parameter: rclpy took any type
            raise error(spec.name, f"wrong type: must be a {spec.type.__name__} or a list of one per joint, "
                                   f"got {type(value).__name__} {value!r}")
        raise error(spec.name, f"must be {spec.type.__name__}, got {type(value).__name__} {value!r}")
    if spec.type is float:
        nan_default = isinstance(spec.default, float) and math.isnan(spec.default)
        if math.isnan(value) and nan_default:
            return
        if not math.isfinite(value):
            raise error(spec.name, f"must be finite{' or NaN' if nan_default else ''}, got {value!r}")
    if spec.type in (int, float):
        lo = -math.inf if spec.low is None else spec.low
        hi = math.inf if spec.high is None else spec.high
        if not lo <= value <= hi:
            raise error(spec.name, f"{value!r} is outside [{spec.low}, {spec.high}] {spec.unit}".rstrip())
    if spec.choices and value not in spec.choices:
        raise error(spec.name, f"must be one of {', '.join(spec.choices)}; got {value!r}")


def coerce(spec: FieldSpec, value: Any, error: Callable[[str, str], Exception]) -> Any:
    """Accept a YAML int for a float and an integral float for an int; check the rest."""
    if isinstance(value, bool) and spec.type is not bool:
        raise error(spec.name, f"must be {spec.type.__name__}, got bool {value!r}")
    if (spec.type is tuple or spec.per_joint) and isinstance(value, (list, tuple)):
        item = spec.type if spec.per_joint else spec.item
        value = tuple(float(v) if item is float and isinstance(v, int) and not isinstance(v, bool) else v
                      for v in value)
        if spec.per_joint and len(value) == 1:
            value = value[0]
    elif spec.type is float and isinstance(value, int):
        value = float(value)
    elif spec.type is int and isinstance(value, float) and value.is_integer():
        value = int(value)
    check_value(spec, value, error)
    return value


def unwrap_params_file(data: Any, error: Callable[[str, str], Exception]) -> dict[str, Any]:
    """The parameters of a ROS params file, or of a flat mapping.

    ``{"<node name or /**>": {"ros__parameters": {...}}}`` (exactly one node entry) gives
    the inner mapping; a flat mapping is returned as it is. Nested mappings inside stay
    nested (``trajectory: {kind: ...}``); :func:`flatten` joins them with dots.
    """
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        raise error("<file>", f"expected a mapping, got {type(data).__name__}")
    if len(data) == 1:
        ((key, body),) = data.items()
        if isinstance(body, Mapping) and "ros__parameters" in body:
            inner = body["ros__parameters"]
            if not isinstance(inner, Mapping):
                raise error(f"{key}.ros__parameters", "must be a mapping")
            return dict(inner)
    return dict(data)


#: Parameters every rclpy node declares itself (``use_sim_time``, the type-description
#: service switch, QoS overrides): a params file may set them for any node, and no node's
#: own settings know them.
ROS_OWN_PARAMETERS = ("use_sim_time", "start_type_description_service")


def is_ros_own_parameter(name: str) -> bool:
    """True for a parameter rclpy declares itself (see ``ROS_OWN_PARAMETERS``)."""
    return name in ROS_OWN_PARAMETERS or name.startswith("qos_overrides.")


def flatten(values: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}`` (ROS parameter names of nested YAML keys)."""
    out: dict[str, Any] = {}
    for k, v in values.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out
