"""The bag reader: one streaming pass over an MCAP file, tolerant of a file cut short.

A recorder killed outright (SIGKILL) or a full disk leaves a file without summary and
footer, possibly ending inside a chunk. :func:`iter_records` reads such a file record by
record, in file order, and ends quietly after the last complete record; every chunk
flushed before the cut is read. :class:`BagReader` builds on it: each message with its
channel and schema, and whether the file was complete. ``ilc_report``
(:func:`ilc_qp_ros.report.read_bag`) and :func:`~.recovery.recover` both read through it.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

from mcap.exceptions import McapError
from mcap.records import Channel, Footer, Message, Schema
from mcap.stream_reader import StreamReader

from .errors import BagError

__all__ = ["BagMessage", "BagReader", "iter_records"]

_MAGIC = b"\x89MCAP0\r\n"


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


@dataclass(frozen=True)
class BagMessage:
    """One message of a bag with the channel it was written on.

    Attributes:
        channel: the MCAP Channel record (``topic``, ``metadata``: offered QoS, type hash).
        schema: the channel's Schema record (``name`` ``pkg/msg/Type``, ``data`` the
            message definition), or None for a channel without schema.
        message: the MCAP Message record (``data`` CDR bytes, ``log_time``, ``publish_time``).
    """

    channel: Channel
    schema: Schema | None
    message: Message

    @property
    def topic(self) -> str:
        """The topic name."""
        return str(self.channel.topic)


class BagReader:
    """The messages of an MCAP bag file, in file order, in one streaming pass.

    Iterate it to get :class:`BagMessage` objects; afterwards :attr:`complete` says
    whether the file ended with its footer (False for a file cut short, whose messages
    up to the last complete chunk were all yielded).

    Args:
        path: the ``.mcap`` file.
        strict: raise :class:`BagError` at a cut instead of ending quietly.
    """

    def __init__(self, path: str | os.PathLike[str], *, strict: bool = False) -> None:
        self.path = Path(path)
        self.strict = strict
        self.complete = False

    def __iter__(self) -> Iterator[BagMessage]:
        """Yield every message.

        Raises:
            BagError: not an MCAP file; a message on a channel not defined before it (a
                malformed file); (``strict``) the file is cut short.
        """
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        self.complete = False
        for record in iter_records(self.path, strict=self.strict):
            if isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is None:
                    raise BagError(f"{str(self.path)!r}: message on unknown channel {record.channel_id}")
                yield BagMessage(channel, schemas.get(channel.schema_id), record)
            elif isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Footer):
                self.complete = True
