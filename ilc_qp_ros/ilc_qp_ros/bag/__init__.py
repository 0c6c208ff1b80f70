"""ROS 2 bags as MCAP files, laid out as rosbag2's MCAP storage plugin (Jazzy) writes them.

Modules, one concept each:

- :mod:`.definitions`: message definition text and RIHS01 hash per type (rosbags'
  typestore, else the installed ``.msg`` files);
- :mod:`.metadata`: the offered-QoS YAML of a channel and rosbag2's ``metadata.yaml``;
- :mod:`.writer`: :class:`BagWriter`, on ``mcap``'s writer;
- :mod:`.reader`: the one streaming reader (:class:`BagReader`, :func:`iter_records`),
  tolerant of a file cut short;
- :mod:`.recovery`: :func:`recover`, a file cut short rewritten as a finished bag.

What a file written by :class:`BagWriter` holds, record by record:

- Header: profile ``ros2`` and a library string naming this writer and the ``mcap`` package.
- One Schema per message type: name ``pkg/msg/Type``, encoding ``ros2msg``, data the
  *complete message definition*: the type's fields and constants, then every type it uses,
  each once, in the order first met (depth first), each preceded by a line of 80 ``=``
  and a line ``MSG: pkg/Type`` (rosbag2's "ros2msg" encoding, as rosbags'
  ``generate_msgdef`` writes it).
- One Channel per topic: message encoding ``cdr``, metadata ``offered_qos_profiles`` (the
  YAML text rosbag2 writes: a list with one entry per publisher, policies as lower-case
  names, durations as ``sec``/``nsec``) and ``topic_type_hash`` (RIHS01 hash).
- Messages: CDR bytes, ``log_time`` = time received, ``publish_time`` = the publisher's
  source timestamp, both in ns since the Unix epoch.
- Zstd- or LZ4-compressed chunks with message indexes; :meth:`BagWriter.flush` closes the
  open chunk and pushes it to the operating system, so a process killed afterwards still
  leaves every flushed chunk readable by the streaming reader.
- On :meth:`BagWriter.close`: a ``rosbag2`` Metadata record (``serialized_metadata``, the
  bag's metadata as YAML), then the summary section (schemas, channels, statistics, chunk
  indexes, summary offsets) and the footer. Optionally a ``metadata.yaml`` (rosbag2
  format version 9) beside the file, so that ``ros2 bag info DIR`` works on the folder.
"""

from __future__ import annotations

from .definitions import (
    MessageDefinition,
    find_definition,
    parse_type_name,
    type_name_of,
)
from .errors import BagError, DefinitionNotFoundError
from .metadata import METADATA_VERSION, QosPolicy, bag_metadata, parse_qos_profiles, qos_profiles_yaml
from .reader import BagMessage, BagReader, iter_records
from .recovery import RecoveryReport, recover
from .writer import BagWriter, compressions_available

__all__ = [
    "METADATA_VERSION",
    "BagError",
    "BagMessage",
    "BagReader",
    "BagWriter",
    "DefinitionNotFoundError",
    "MessageDefinition",
    "QosPolicy",
    "RecoveryReport",
    "bag_metadata",
    "compressions_available",
    "find_definition",
    "iter_records",
    "parse_qos_profiles",
    "parse_type_name",
    "qos_profiles_yaml",
    "recover",
    "type_name_of",
]
