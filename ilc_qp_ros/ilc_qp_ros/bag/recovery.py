"""Recovery: a file cut short (a killed recorder) rewritten as a finished bag."""

from __future__ import annotations

import os
from dataclasses import dataclass, field

from .errors import BagError
from .metadata import parse_qos_profiles
from .reader import BagReader
from .writer import BagWriter

__all__ = ["RecoveryReport", "recover"]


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

    Raises:
        BagError: ``src`` is not an MCAP file, or a channel of it has no schema.
    """
    report = RecoveryReport()
    reader = BagReader(src)
    with BagWriter(dst, write_metadata_yaml=write_metadata_yaml) as out:
        for item in reader:
            if not out.has_topic(item.topic):
                if item.schema is None:
                    raise BagError(f"{os.fspath(src)!r}: channel {item.topic} has no schema")
                metadata = item.channel.metadata
                out.add_topic(
                    item.topic,
                    item.schema.name,
                    parse_qos_profiles(metadata.get("offered_qos_profiles", "")),
                    type_hash=metadata.get("topic_type_hash", ""),
                    message_definition=item.schema.data.decode("utf-8"),
                )
            message = item.message
            out.write(item.topic, message.data, message.log_time, message.publish_time)
            report.messages[item.topic] = report.messages.get(item.topic, 0) + 1
    report.source_complete = reader.complete
    return report
