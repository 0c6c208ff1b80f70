"""The one exception type of the topic contract, with a machine-readable kind."""

from __future__ import annotations

import enum


class ErrorKind(str, enum.Enum):
    """What is wrong with a refused message (the ``kind`` of refusal counters and statuses)."""

    EMPTY = "empty"                #: no data and no layout at all
    TYPE = "type"                  #: not the message type the topic carries
    LAYOUT = "layout"              #: dims, labels, strides or data offset not as the contract says
    LENGTH = "length"              #: wrong number of samples, channels, joints or values
    NON_FINITE = "non-finite"      #: NaN or Inf among the values
    HEADER = "header"              #: a bad integer header field (trial index, sequence number)
    FLAGS = "flags"                #: saturated flags other than 0.0 / 1.0
    VALUE = "value"                #: an encoder argument of the wrong type or range

    def __str__(self) -> str:
        return self.value


class ContractError(ValueError):
    """A message does not follow the ilc_qp_ros topic contract.

    Raised by every ``decode_*`` (and ``encode_*``) function. The text says what is wrong
    (which field, what was expected, what arrived), so a node can log it as is; ``kind``
    classifies it for counters and diagnostics without parsing the text.
    """

    def __init__(self, message: str, kind: ErrorKind = ErrorKind.LAYOUT) -> None:
        super().__init__(message)
        self.kind = ErrorKind(kind)
