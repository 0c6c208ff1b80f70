"""Write ROS 2 bags as MCAP files the way rosbag2's MCAP storage plugin (Jazzy) writes them.

What a file written by :class:`BagWriter` holds, record by record:

- Header: profile ``ros2`` and a library string naming this writer and the ``mcap`` package.
- One Schema per message type: name ``pkg/msg/Type``, encoding ``ros2msg``, data the
  *complete message definition*: the type's ``.msg`` file from the installed interface
  definitions (``<prefix>/share/<pkg>/msg/<Type>.msg``, found through the ament index),
  then every type it depends on, each once, depth first, in sorted order, each preceded by
  a line of 80 ``=`` and a line ``MSG: pkg/Type`` (rosbag2's "ros2msg" encoding).
- One Channel per topic: message encoding ``cdr``, metadata ``offered_qos_profiles`` (the
  YAML text rosbag2 writes: a list with one entry per publisher, policies as lower-case
  names, durations as ``sec``/``nsec``) and ``topic_type_hash`` (RIHS01 hash).
- Messages: CDR bytes, ``log_time`` = time received, ``publish_time`` = the publisher's
  source timestamp, both in ns since the Unix epoch.
- Zstd- or LZ4-compressed chunks with message indexes; :meth:`BagWriter.flush` closes the
  open chunk and pushes it to the operating system, so a process killed afterwards still
  leaves every flushed chunk readable by a tolerant (streaming) reader.
- On :meth:`BagWriter.close`: a ``rosbag2`` Metadata record (``serialized_metadata``, the
  bag's metadata as YAML), then the summary section (schemas, channels, statistics, chunk
  indexes, summary offsets) and the footer. Optionally a ``metadata.yaml`` (rosbag2
  format version 9) beside the file, so that ``ros2 bag info DIR`` works on the folder.

Reading back: :func:`iter_records` streams a file record by record and stops quietly at
a truncated end (the state a SIGKILL leaves), and :func:`recover` rewrites the complete
part of such a file as a finished MCAP file.
"""

from __future__ import annotations

import json
import os
import struct
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Iterable, Iterator, Mapping, Sequence

import yaml
from mcap import writer as _mcap_writer
from mcap.exceptions import McapError
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

__all__ = [
    "BagError",
    "BagWriter",
    "DefinitionNotFoundError",
    "DELIMITER",
    "QosPolicy",
    "RecoveryReport",
    "bag_metadata",
    "compressions_available",
    "find_interface_file",
    "full_message_definition",
    "iter_records",
    "msg_dependencies",
    "parse_type_name",
    "qos_profiles_yaml",
    "recover",
    "type_description_hash",
    "type_name_of",
]

#: The line that separates the definitions of a complete ``ros2msg`` definition.
DELIMITER = "=" * 80
METADATA_VERSION = 9  # rosbag2 bag metadata version of ROS 2 Jazzy
PRIMITIVE_TYPES = frozenset(
    "bool byte char float32 float64 int8 uint8 int16 uint16 int32 uint32 int64 uint64 "
    "string wstring".split()
)
_MAX_DEPTH = 50
_INFINITE_NS = 2**63 - 1
_MAGIC = b"\x89MCAP0\r\n"
_LIBRARY = f"ilc_qp_ros trial_recorder; {_mcap_writer.LIBRARY_IDENTIFIER}"


class BagError(ValueError):
    """Bad input to the bag writer or reader: the text says which value and why."""


class DefinitionNotFoundError(BagError, LookupError):
    """No installed ``.msg`` definition for a message type (not in the ament index)."""


# --------------------------------------------------------------------------- type names


def parse_type_name(type_name: str) -> tuple[str, str, str]:
    """Split ``pkg/msg/Type`` or ``pkg/Type`` into ``(pkg, "msg", "Type")``.

    Raises:
        BagError: the name has another shape.
    """
    parts = type_name.split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3 or parts[1] not in ("msg", "srv", "action") or not all(
        p and (p[0].isalpha()) and p.replace("_", "").isalnum() for p in parts
    ):
        raise BagError(f"message type name must look like 'pkg/msg/Type' or 'pkg/Type', got {type_name!r}")
    return parts[0], parts[1], parts[2]


def type_name_of(msg_type: type | object) -> str:
    """The ROS type name ``pkg/msg/Type`` of a generated Python message class (or instance)."""
    cls = msg_type if isinstance(msg_type, type) else type(msg_type)
    module = getattr(cls, "__module__", "")
    parts = module.split(".")
    if len(parts) < 2 or parts[1] not in ("msg", "srv", "action"):
        raise BagError(f"{cls!r} is not a generated ROS message class (module {module!r})")
    return f"{parts[0]}/{parts[1]}/{cls.__name__}"


def _share_directory(package: str) -> Path:
    """``share/<package>`` from the ament index; falls back to this interpreter's prefix."""
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

        try:
            return Path(get_package_share_directory(package))
        except (PackageNotFoundError, OSError):  # OSError: AMENT_PREFIX_PATH unset
            pass
    except ImportError:
        pass
    candidate = Path(sys.prefix) / "share" / package
    if (candidate / "package.xml").exists() or candidate.is_dir():
        return candidate
    raise DefinitionNotFoundError(
        f"package {package!r} is not in the ament index (AMENT_PREFIX_PATH="
        f"{os.environ.get('AMENT_PREFIX_PATH', '')!r}) nor under {sys.prefix}/share"
    )


def find_interface_file(type_name: str, extension: str = ".msg") -> Path:
    """Path of the installed definition file of ``type_name`` (``.msg`` or ``.json``)."""
    package, kind, name = parse_type_name(type_name)
    path = _share_directory(package) / kind / f"{name}{extension}"
    if not path.is_file():
        raise DefinitionNotFoundError(f"no {extension} definition for {type_name!r}: {path} does not exist")
    return path


def msg_dependencies(text: str, package: str) -> list[str]:
    """Non-primitive field types of a ``.msg`` text, as sorted ``pkg/Type`` names.

    Comments and constants are skipped; a type without a package is taken from
    ``package``; array (``[]``, ``[N]``, ``[<=N]``) and string bounds are dropped.
    """
    deps: set[str] = set()
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line or line == "---":
            continue
        field_type = line.split()[0]
        field_type = field_type.split("[", 1)[0].split("<=", 1)[0]
        if field_type in PRIMITIVE_TYPES:
            continue
        if "/" not in field_type:
            field_type = f"{package}/{field_type}"
        parts = field_type.split("/")
        if len(parts) == 3:  # pkg/msg/Type written in full
            field_type = f"{parts[0]}/{parts[2]}"
        deps.add(field_type)
    return sorted(deps)


def full_message_definition(type_name: str) -> str:
    """The complete ``ros2msg`` definition of ``type_name``, as rosbag2 stores it.

    The type's own ``.msg`` text first; then each dependency not yet included, in
    sorted order and depth first: a newline, :data:`DELIMITER`, ``MSG: pkg/Type``
    and that type's text (with its own dependencies after it).

    Raises:
        DefinitionNotFoundError: a definition file is missing.
        BagError: the type name is malformed, or the dependencies nest too deep.
    """
    seen: set[str] = set()
    cache: dict[str, str] = {}

    def text_of(name: str) -> str:
        if name not in cache:
            cache[name] = find_interface_file(name).read_text(encoding="utf-8")
        return cache[name]

    def expand(name: str, depth: int) -> str:
        if depth <= 0:
            raise BagError(f"message definition of {type_name!r} nests deeper than {_MAX_DEPTH} levels")
        package = parse_type_name(name)[0]
        text = text_of(name)
        out = [text]
        for dep in msg_dependencies(text, package):
            if dep not in seen:
                seen.add(dep)
                out.append(f"\n{DELIMITER}\nMSG: {dep}\n")
                out.append(expand(dep, depth - 1))
        return "".join(out)

    return expand(type_name, _MAX_DEPTH)


def type_description_hash(type_name: str) -> str:
    """The RIHS01 type hash of ``type_name`` from its installed ``.json`` description, or ''."""
    try:
        path = find_interface_file(type_name, ".json")
    except DefinitionNotFoundError:
        return ""
    package, kind, name = parse_type_name(type_name)
    full = f"{package}/{kind}/{name}"
    try:
        hashes = json.loads(path.read_text(encoding="utf-8")).get("type_hashes", [])
    except (OSError, ValueError):
        return ""
    for entry in hashes:
        if entry.get("type_name") == full:
            return str(entry.get("hash_string", ""))
    return ""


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

    def increase_indent(self, flow: bool = False, indentless: bool = False):  # noqa: D102
        return super().increase_indent(flow, False)


def _dump_yaml(data: Any) -> str:
    return yaml.dump(data, Dumper=_IndentedDumper, sort_keys=False, default_flow_style=False)


def _as_policies(profiles: Iterable[Any]) -> list[QosPolicy]:
    return [p if isinstance(p, QosPolicy) else QosPolicy.from_profile(p) for p in profiles]


def qos_profiles_yaml(profiles: Iterable[Any]) -> str:
    """The ``offered_qos_profiles`` channel-metadata text: a YAML list, one entry per profile.

    Accepts :class:`QosPolicy` objects or ``rclpy.qos.QoSProfile`` objects; an empty
    input gives ``''`` (what rosbag2 writes when it knows no publisher).
    """
    items = [p.to_dict() for p in _as_policies(profiles)]
    return _dump_yaml(items).rstrip("\n") if items else ""


# --------------------------------------------------------------------------- writer


def compressions_available() -> list[str]:
    """Chunk compressions the installed ``mcap`` writer can use, best first."""
    out = []
    if getattr(_mcap_writer, "zstandard", None) is not None:
        out.append("zstd")
    if getattr(_mcap_writer, "lz4", None) is not None:
        out.append("lz4")
    return out + ["none"]


_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


@dataclass
class _Topic:
    channel_id: int
    type_name: str
    qos: list[QosPolicy]
    type_hash: str
    count: int = 0


@dataclass
class _Stats:
    start_ns: int | None = None
    end_ns: int | None = None
    count: int = 0

    def add(self, t: int) -> None:
        self.start_ns = t if self.start_ns is None else min(self.start_ns, t)
        self.end_ns = t if self.end_ns is None else max(self.end_ns, t)
        self.count += 1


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


class BagWriter:
    """An MCAP file written as rosbag2's MCAP storage plugin writes one (see the module doc).

    Args:
        path: the ``.mcap`` file to create. Its folder is created if missing.
        chunk_size: bytes of uncompressed records after which a chunk is closed (1 MiB).
        compression: ``"zstd"``, ``"lz4"`` or ``"none"`` (see :func:`compressions_available`).
        write_metadata_yaml: also write ``metadata.yaml`` (rosbag2 bag format 9) into the
            file's folder on :meth:`close`, making that folder a rosbag2 bag directory.
        overwrite: replace an existing file; otherwise an existing file is an error.
        ros_distro: recorded in the metadata (default ``$ROS_DISTRO`` or ``jazzy``).
        custom_data: string key/values for the metadata's ``custom_data``.

    Raises:
        BagError: bad compression or chunk size; FileExistsError: ``path`` exists.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        chunk_size: int = 1024 * 1024,
        compression: str = "zstd",
        write_metadata_yaml: bool = False,
        overwrite: bool = False,
        ros_distro: str | None = None,
        custom_data: Mapping[str, str] | None = None,
        library: str = _LIBRARY,
    ) -> None:
        if compression not in _COMPRESSION:
            raise BagError(f"compression must be one of {sorted(_COMPRESSION)}, got {compression!r}")
        if compression not in compressions_available():
            raise BagError(f"compression {compression!r} is not supported by the installed mcap package")
        if int(chunk_size) < 1:
            raise BagError(f"chunk_size must be >= 1 byte, got {chunk_size}")
        self.path = Path(path)
        if self.path.suffix != ".mcap":
            raise BagError(f"bag file name must end in .mcap, got {str(self.path)!r}")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._stream: IO[bytes] = open(self.path, "wb" if overwrite else "xb")
        self._writer = Writer(self._stream, chunk_size=int(chunk_size), compression=_COMPRESSION[compression])
        self._writer.start(profile="ros2", library=library)
        self._stream.flush()  # a process killed before its first chunk still leaves an MCAP header
        self._schemas: dict[str, int] = {}
        self._topics: dict[str, _Topic] = {}
        self._stats = _Stats()
        self._write_yaml = bool(write_metadata_yaml)
        self.ros_distro = ros_distro or os.environ.get("ROS_DISTRO") or "jazzy"
        self.custom_data = dict(custom_data or {})
        self.closed = False
        self.chunks_flushed = 0
        self.pending_messages = 0  # written since the last flush (not yet safe from a SIGKILL)

    # -- topics

    def add_topic(
        self,
        topic: str,
        type_name: str,
        offered_qos: Iterable[Any] = (),
        type_hash: str | None = None,
        message_definition: str | None = None,
    ) -> int:
        """Register ``topic`` (schema once per type, one channel per topic); return its channel id.

        Args:
            topic: fully qualified topic name, e.g. ``/joint_states``.
            type_name: ``pkg/msg/Type``.
            offered_qos: the QoS profiles offered by the topic's publishers
                (:class:`QosPolicy` or ``rclpy`` profiles).
            type_hash: RIHS01 hash; looked up from the installed description if None.
            message_definition: complete ``ros2msg`` text; built from the installed
                definitions if None.

        Raises:
            BagError: the writer is closed, the topic is registered with another type,
                or the type name is malformed; DefinitionNotFoundError: no definition.
        """
        self._check_open()
        if not topic.startswith("/"):
            raise BagError(f"topic name must be fully qualified (start with '/'), got {topic!r}")
        package, kind, name = parse_type_name(type_name)
        type_name = f"{package}/{kind}/{name}"
        if topic in self._topics:
            known = self._topics[topic]
            if known.type_name != type_name:
                raise BagError(f"topic {topic!r} is registered as {known.type_name}, not {type_name}")
            return known.channel_id
        if type_name not in self._schemas:
            text = full_message_definition(type_name) if message_definition is None else message_definition
            self._schemas[type_name] = self._writer.register_schema(
                name=type_name, encoding="ros2msg", data=text.encode("utf-8")
            )
        qos = _as_policies(offered_qos)
        thash = type_description_hash(type_name) if type_hash is None else type_hash
        channel_id = self._writer.register_channel(
            topic=topic,
            message_encoding="cdr",
            schema_id=self._schemas[type_name],
            metadata={"offered_qos_profiles": qos_profiles_yaml(qos), "topic_type_hash": thash},
        )
        self._topics[topic] = _Topic(channel_id, type_name, qos, thash)
        return channel_id

    def has_topic(self, topic: str) -> bool:
        return topic in self._topics

    @property
    def topics(self) -> dict[str, str]:
        """Registered topics: name -> type name."""
        return {k: v.type_name for k, v in self._topics.items()}

    @property
    def message_counts(self) -> dict[str, int]:
        return {k: v.count for k, v in self._topics.items()}

    @property
    def message_count(self) -> int:
        return self._stats.count

    # -- messages

    def write(self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Append one CDR-serialised message (bytes as received or from ``serialize_message``).

        Args:
            log_time_ns: receive time, ns since the Unix epoch.
            publish_time_ns: the publisher's source timestamp; ``log_time_ns`` if None or 0.
        """
        self._check_open()
        entry = self._topics.get(topic)
        if entry is None:
            raise BagError(f"topic {topic!r} is not registered; call add_topic first")
        log_time_ns = int(log_time_ns)
        if log_time_ns < 0:
            raise BagError(f"log time must be >= 0 ns, got {log_time_ns}")
        pub = int(publish_time_ns) if publish_time_ns else log_time_ns
        self._writer.add_message(
            channel_id=entry.channel_id, log_time=log_time_ns, data=bytes(data), publish_time=pub, sequence=0
        )
        entry.count += 1
        self.pending_messages += 1
        self._stats.add(log_time_ns)

    def write_message(self, topic: str, msg: Any, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Serialise a ROS message with ``rclpy.serialization`` and :meth:`write` it.

        The topic is registered with the message's type (and no offered QoS) if new.
        """
        from rclpy.serialization import serialize_message

        if topic not in self._topics:
            self.add_topic(topic, type_name_of(msg))
        elif self._topics[topic].type_name != type_name_of(msg):
            raise BagError(
                f"topic {topic!r} is registered as {self._topics[topic].type_name}, "
                f"message is {type_name_of(msg)}"
            )
        self.write(topic, serialize_message(msg), log_time_ns, publish_time_ns)

    def flush(self) -> None:
        """Close the open chunk (if it holds messages) and hand everything to the OS."""
        self._check_open()
        before = self._stream.tell()
        self._writer.flush()
        self.pending_messages = 0
        if self._stream.tell() != before:
            self.chunks_flushed += 1

    # -- closing

    def metadata(self) -> dict[str, Any]:
        """The bag's ``rosbag2_bagfile_information`` mapping as of now (see :func:`bag_metadata`)."""
        start = self._stats.start_ns or 0
        duration = (self._stats.end_ns - start) if self._stats.end_ns is not None else 0
        topics = [(k, v.type_name, v.qos, v.type_hash, v.count) for k, v in self._topics.items()]
        return bag_metadata(self.path.name, topics, start, duration, self.ros_distro, self.custom_data)

    def close(self) -> None:
        """Write the ``rosbag2`` metadata record, the summary and footer; then metadata.yaml.

        Safe to call twice. After it, the file is a complete MCAP file.
        """
        if self.closed:
            return
        self.closed = True
        try:
            self._writer.flush()
            meta = self.metadata()
            self._writer.add_metadata("rosbag2", {"serialized_metadata": _dump_yaml(meta)})
            self._writer.finish()
            self._stream.flush()
            os.fsync(self._stream.fileno())
        finally:
            self._stream.close()
        if self._write_yaml:
            target = self.path.parent / "metadata.yaml"
            tmp = target.with_suffix(".yaml.tmp")
            tmp.write_text(_dump_yaml({"rosbag2_bagfile_information": meta}), encoding="utf-8")
            tmp.replace(target)

    def _check_open(self) -> None:
        if self.closed:
            raise BagError(f"bag {str(self.path)!r} is closed")

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------- reading back


def iter_records(path: str | os.PathLike[str], *, strict: bool = False) -> Iterator[Any]:
    """Stream the records of an MCAP file in file order, chunks expanded.

    A file cut short (a recorder killed with SIGKILL, a full disk) ends quietly after
    the last complete record: every chunk flushed before the cut is yielded. With
    ``strict=True`` such a file raises :class:`BagError` instead.

    Raises:
        BagError: the file does not start like an MCAP file, or (``strict``) is cut short.
    """
    with open(path, "rb") as stream:
        if stream.read(len(_MAGIC)) != _MAGIC:
            raise BagError(f"{os.fspath(path)!r} is not an MCAP file (bad magic bytes)")
        stream.seek(0)
        records = StreamReader(stream, record_size_limit=1 << 32).records
        while True:
            try:
                record = next(records)
            except StopIteration:
                return
            except (McapError, EOFError, struct.error) as exc:  # mcap raises EndOfFile at a cut
                if strict:
                    raise BagError(f"{os.fspath(path)!r} ends early: {type(exc).__name__}: {exc}") from None
                return
            yield record


@dataclass
class RecoveryReport:
    """What :func:`recover` copied: messages per topic and whether the source was complete."""

    messages: dict[str, int] = field(default_factory=dict)
    source_complete: bool = False


def recover(
    src: str | os.PathLike[str], dst: str | os.PathLike[str], *, write_metadata_yaml: bool = False
) -> RecoveryReport:
    """Copy every complete message of ``src`` (possibly cut short) into a finished bag ``dst``.

    Schemas, channel metadata (offered QoS, type hash) and timestamps are kept.
    """
    report = RecoveryReport()
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    from mcap.records import Footer

    with BagWriter(dst, write_metadata_yaml=write_metadata_yaml) as out:
        for record in iter_records(src):
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is None:
                    raise BagError(f"{os.fspath(src)!r}: message on unknown channel {record.channel_id}")
                if not out.has_topic(channel.topic):
                    schema = schemas.get(channel.schema_id)
                    if schema is None:
                        raise BagError(f"{os.fspath(src)!r}: channel {channel.topic} has no schema")
                    qos_text = channel.metadata.get("offered_qos_profiles", "")
                    qos = [QosPolicy(**_qos_kwargs(d)) for d in (yaml.safe_load(qos_text) or [])]
                    out.add_topic(
                        channel.topic,
                        schema.name,
                        qos,
                        type_hash=channel.metadata.get("topic_type_hash", ""),
                        message_definition=schema.data.decode("utf-8"),
                    )
                out.write(channel.topic, record.data, record.log_time, record.publish_time)
                report.messages[channel.topic] = report.messages.get(channel.topic, 0) + 1
            elif isinstance(record, Footer):
                report.source_complete = True
    return report


def _qos_kwargs(d: Mapping[str, Any]) -> dict[str, Any]:
    def ns(t: Mapping[str, int]) -> int:
        return int(t["sec"]) * 1_000_000_000 + int(t["nsec"])

    return {
        "history": str(d["history"]),
        "depth": int(d["depth"]),
        "reliability": str(d["reliability"]),
        "durability": str(d["durability"]),
        "deadline_ns": ns(d["deadline"]),
        "lifespan_ns": ns(d["lifespan"]),
        "liveliness": str(d["liveliness"]),
        "liveliness_lease_duration_ns": ns(d["liveliness_lease_duration"]),
        "avoid_ros_namespace_conventions": bool(d["avoid_ros_namespace_conventions"]),
    }
