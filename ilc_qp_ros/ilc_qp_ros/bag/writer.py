"""The bag writer: an MCAP file laid out as rosbag2's MCAP storage plugin (Jazzy) writes one.

Built on ``mcap``'s :class:`~mcap.writer.Writer`, whose chunks :meth:`BagWriter.flush`
closes on demand: a process killed after a flush still leaves every flushed chunk on
disk, complete and readable by a streaming reader (:mod:`.reader`). The layout is
described in the package documentation (:mod:`ilc_qp_ros.bag`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Iterable, Mapping

from mcap import writer as _mcap_writer
from mcap.writer import CompressionType, Writer

from .definitions import find_definition, parse_type_name, type_name_of
from .errors import BagError, DefinitionNotFoundError
from .metadata import QosPolicy, as_policies, bag_metadata, dump_yaml, qos_profiles_yaml, write_metadata_yaml

__all__ = ["BagWriter", "compressions_available"]

_LIBRARY = f"ilc_qp_ros trial_recorder; {_mcap_writer.LIBRARY_IDENTIFIER}"
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


def compressions_available() -> list[str]:
    """Chunk compressions the installed ``mcap`` writer can use, best first."""
    out = []
    if getattr(_mcap_writer, "zstandard", None) is not None:
        out.append("zstd")
    if getattr(_mcap_writer, "lz4", None) is not None:
        out.append("lz4")
    return out + ["none"]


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


def _hash_or_empty(type_name: str) -> str:
    """The type's RIHS01 hash, or '' when no definition of it is known (as rosbag2 records)."""
    try:
        return find_definition(type_name).type_hash
    except DefinitionNotFoundError:
        return ""


class BagWriter:
    """An MCAP file written as rosbag2's MCAP storage plugin writes one (see the package doc).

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
            type_hash: RIHS01 hash the publishers announce; the type's own (see
                :func:`~.definitions.find_definition`) if None.
            message_definition: complete ``ros2msg`` text; the type's definition (see
                :func:`~.definitions.find_definition`, which is given ``type_hash``) if None.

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
        if message_definition is None:
            definition = find_definition(type_name, type_hash)
            text = definition.text
            thash = definition.type_hash if type_hash is None else type_hash
        else:
            text = message_definition
            thash = _hash_or_empty(type_name) if type_hash is None else type_hash
        if type_name not in self._schemas:
            self._schemas[type_name] = self._writer.register_schema(
                name=type_name, encoding="ros2msg", data=text.encode("utf-8")
            )
        qos = as_policies(offered_qos)
        channel_id = self._writer.register_channel(
            topic=topic,
            message_encoding="cdr",
            schema_id=self._schemas[type_name],
            metadata={"offered_qos_profiles": qos_profiles_yaml(qos), "topic_type_hash": thash},
        )
        self._topics[topic] = _Topic(channel_id, type_name, qos, thash)
        return channel_id

    def has_topic(self, topic: str) -> bool:
        """Whether ``topic`` is registered."""
        return topic in self._topics

    @property
    def topics(self) -> dict[str, str]:
        """Registered topics: name -> type name."""
        return {k: v.type_name for k, v in self._topics.items()}

    @property
    def message_counts(self) -> dict[str, int]:
        """Messages written so far, per topic."""
        return {k: v.count for k, v in self._topics.items()}

    @property
    def message_count(self) -> int:
        """Messages written so far."""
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
        """The bag's ``rosbag2_bagfile_information`` mapping as of now (see :func:`~.metadata.bag_metadata`)."""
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
            self._writer.add_metadata("rosbag2", {"serialized_metadata": dump_yaml(meta)})
            self._writer.finish()
            self._stream.flush()
            os.fsync(self._stream.fileno())
        finally:
            self._stream.close()
        if self._write_yaml:
            write_metadata_yaml(self.path.parent, meta)

    def _check_open(self) -> None:
        if self.closed:
            raise BagError(f"bag {str(self.path)!r} is closed")

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
