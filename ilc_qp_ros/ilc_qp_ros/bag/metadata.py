"""rosbag2's metadata of a bag: the offered-QoS YAML of a channel and ``metadata.yaml`` (version 9).

Both are YAML as rosbag2 (yaml-cpp) writes it: keys in rosbag2's order, block sequences
indented inside mappings. The same mapping goes into the MCAP file's ``rosbag2`` Metadata
record (``serialized_metadata``) and, for a bag folder, into ``metadata.yaml`` under
``rosbag2_bagfile_information``, which is what ``ros2 bag info DIR`` reads.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import yaml

from .errors import BagError

__all__ = [
    "METADATA_VERSION",
    "QosPolicy",
    "as_policies",
    "bag_metadata",
    "dump_yaml",
    "parse_qos_profiles",
    "qos_profiles_yaml",
    "write_metadata_yaml",
]

METADATA_VERSION = 9  # rosbag2 bag metadata version of ROS 2 Jazzy
_INFINITE_NS = 2**63 - 1


# --------------------------------------------------------------------------- QoS


def _policy_name(value: Any) -> str:
    if isinstance(value, str):
        return value.lower()
    name = getattr(value, "name", None)
    if name is None:
        raise BagError(f"QoS policy {value!r} has no name")
    return str(name).lower()


def _duration_ns(value: Any) -> int:
    if isinstance(value, int):
        return value
    ns = getattr(value, "nanoseconds", None)
    if ns is None:
        raise BagError(f"QoS duration {value!r} is neither ns nor an rclpy Duration")
    return int(ns)


def _sec_nsec(ns: int) -> dict[str, int]:
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def _ns(t: Mapping[str, Any]) -> int:
    return int(t["sec"]) * 1_000_000_000 + int(t["nsec"])


@dataclass(frozen=True)
class QosPolicy:
    """One QoS profile as rosbag2 records it (policies as lower-case rmw names, durations in ns).

    ``history`` is ``keep_last``, ``keep_all``, ``system_default`` or ``unknown`` (what DDS
    discovery reports for a remote publisher, with depth 0); ``reliability`` ``reliable`` or
    ``best_effort``; ``durability`` ``volatile`` or ``transient_local``; ``liveliness``
    ``automatic`` or ``manual_by_topic``. Durations of 2**63 - 1 ns mean infinite.
    """

    history: str = "keep_last"
    depth: int = 10
    reliability: str = "reliable"
    durability: str = "volatile"
    deadline_ns: int = _INFINITE_NS
    lifespan_ns: int = _INFINITE_NS
    liveliness: str = "automatic"
    liveliness_lease_duration_ns: int = _INFINITE_NS
    avoid_ros_namespace_conventions: bool = False

    @classmethod
    def from_profile(cls, profile: Any) -> "QosPolicy":
        """From an ``rclpy.qos.QoSProfile`` (duck-typed: enum members and Durations)."""
        return cls(
            history=_policy_name(profile.history),
            depth=int(profile.depth),
            reliability=_policy_name(profile.reliability),
            durability=_policy_name(profile.durability),
            deadline_ns=_duration_ns(profile.deadline),
            lifespan_ns=_duration_ns(profile.lifespan),
            liveliness=_policy_name(profile.liveliness),
            liveliness_lease_duration_ns=_duration_ns(profile.liveliness_lease_duration),
            avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions),
        )

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "QosPolicy":
        """The inverse of :meth:`to_dict`.

        Raises:
            BagError: a key is missing or a value has the wrong shape.
        """
        try:
            return cls(
                history=str(d["history"]),
                depth=int(d["depth"]),
                reliability=str(d["reliability"]),
                durability=str(d["durability"]),
                deadline_ns=_ns(d["deadline"]),
                lifespan_ns=_ns(d["lifespan"]),
                liveliness=str(d["liveliness"]),
                liveliness_lease_duration_ns=_ns(d["liveliness_lease_duration"]),
                avoid_ros_namespace_conventions=bool(d["avoid_ros_namespace_conventions"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise BagError(f"not a rosbag2 QoS profile: {dict(d)!r} ({type(exc).__name__}: {exc})") from None

    def to_dict(self) -> dict[str, Any]:
        """The mapping rosbag2 (metadata version 9) writes for this profile, in its key order."""
        return {
            "history": self.history,
            "depth": int(self.depth),
            "reliability": self.reliability,
            "durability": self.durability,
            "deadline": _sec_nsec(self.deadline_ns),
            "lifespan": _sec_nsec(self.lifespan_ns),
            "liveliness": self.liveliness,
            "liveliness_lease_duration": _sec_nsec(self.liveliness_lease_duration_ns),
            "avoid_ros_namespace_conventions": bool(self.avoid_ros_namespace_conventions),
        }


class _IndentedDumper(yaml.SafeDumper):
    """Indents block sequences inside mappings, as yaml-cpp (and so rosbag2) does."""

    def increase_indent(self, flow: bool = False, indentless: bool = False) -> None:  # noqa: D102
        return super().increase_indent(flow, False)


def dump_yaml(data: Any) -> str:
    """``data`` as block YAML in rosbag2's layout (keys in the given order)."""
    return yaml.dump(data, Dumper=_IndentedDumper, sort_keys=False, default_flow_style=False)


def as_policies(profiles: Iterable[Any]) -> list[QosPolicy]:
    """:class:`QosPolicy` objects from QosPolicy or ``rclpy.qos.QoSProfile`` objects."""
    return [p if isinstance(p, QosPolicy) else QosPolicy.from_profile(p) for p in profiles]


def qos_profiles_yaml(profiles: Iterable[Any]) -> str:
    """The ``offered_qos_profiles`` channel-metadata text: a YAML list, one entry per profile.

    Accepts :class:`QosPolicy` objects or ``rclpy.qos.QoSProfile`` objects; an empty
    input gives ``''`` (what rosbag2 writes when it knows no publisher).
    """
    items = [p.to_dict() for p in as_policies(profiles)]
    return dump_yaml(items).rstrip("\n") if items else ""


def parse_qos_profiles(text: str) -> list[QosPolicy]:
    """The profiles of an ``offered_qos_profiles`` text (the inverse of :func:`qos_profiles_yaml`).

    Raises:
        BagError: the text is not such a YAML list.
    """
    try:
        items = yaml.safe_load(text) if text else []
    except yaml.YAMLError as exc:
        raise BagError(f"offered_qos_profiles is not YAML: {exc}") from None
    if not isinstance(items, list) or not all(isinstance(d, Mapping) for d in items):
        raise BagError(f"offered_qos_profiles must be a YAML list of mappings, got {text[:200]!r}")
    return [QosPolicy.from_dict(d) for d in items]


# --------------------------------------------------------------------------- bag metadata


def bag_metadata(
    relative_file: str,
    topics: Sequence[tuple[str, str, Sequence[QosPolicy], str, int]],
    start_ns: int,
    duration_ns: int,
    ros_distro: str,
    custom_data: Mapping[str, str] | None = None,
) -> dict[str, Any]:
    """The ``rosbag2_bagfile_information`` mapping of a one-file MCAP bag (version 9).

    Fields, as rosbag2 documents them: ``version``; ``storage_identifier`` (``mcap``);
    ``duration.nanoseconds`` and ``starting_time.nanoseconds_since_epoch`` (of the log
    times); ``message_count``; ``topics_with_message_count``, each with
    ``topic_metadata`` (``name``, ``type``, ``serialization_format``,
    ``offered_qos_profiles`` as a YAML list in version 9, ``type_description_hash``)
    and ``message_count``; ``compression_format`` and ``compression_mode`` (empty:
    chunk compression lives inside the MCAP file); ``relative_file_paths``; ``files``
    (per file ``path``, ``starting_time``, ``duration``, ``message_count``);
    ``custom_data``; ``ros_distro``.

    Args:
        topics: ``(name, type, offered QoS, type hash, message count)`` per topic.
    """
    count = sum(t[4] for t in topics)
    return {
        "version": METADATA_VERSION,
        "storage_identifier": "mcap",
        "duration": {"nanoseconds": int(duration_ns)},
        "starting_time": {"nanoseconds_since_epoch": int(start_ns)},
        "message_count": int(count),
        "topics_with_message_count": [
            {
                "topic_metadata": {
                    "name": name,
                    "type": type_name,
                    "serialization_format": "cdr",
                    "offered_qos_profiles": [q.to_dict() for q in qos],
                    "type_description_hash": type_hash,
                },
                "message_count": int(n),
            }
            for name, type_name, qos, type_hash, n in topics
        ],
        "compression_format": "",
        "compression_mode": "",
        "relative_file_paths": [relative_file],
        "files": [
            {
                "path": relative_file,
                "starting_time": {"nanoseconds_since_epoch": int(start_ns)},
                "duration": {"nanoseconds": int(duration_ns)},
                "message_count": int(count),
            }
        ],
        "custom_data": dict(custom_data) if custom_data else None,
        "ros_distro": ros_distro,
    }


def write_metadata_yaml(folder: Path, metadata: Mapping[str, Any]) -> Path:
    """Write ``folder/metadata.yaml`` (atomically: a temporary file, then a rename); return its path.

    Args:
        metadata: the mapping of :func:`bag_metadata`.
    """
    target = Path(folder) / "metadata.yaml"
    tmp = target.with_suffix(".yaml.tmp")
    tmp.write_text(dump_yaml({"rosbag2_bagfile_information": dict(metadata)}), encoding="utf-8")
    tmp.replace(target)
    return target
