"""The ilc_qp_ros topic contract: names, QoS profiles and codecs over standard messages.

Pure Python over std_msgs, sensor_msgs and diagnostic_msgs, so every ROS tool can
read the traffic. See :mod:`.topics` for the topic table and :mod:`.codecs` for
the array layouts. :mod:`.fields` (parameter specs) and :mod:`.errors` import no ROS
package, so ROS-free modules may use them; the names below load their modules on first
use.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from .errors import ContractError, ErrorKind

if TYPE_CHECKING:  # the names below, for type checkers
    from .codecs import (  # noqa: F401
        DIAGNOSTIC_NAME,
        MEASURED_SIGNALS,
        TRIAL_SIGNALS,
        JointSample,
        Reference,
        TrialDiagnostics,
        TrialRecord,
        decode_desired,
        decode_diagnostics,
        decode_joint_state,
        decode_reference,
        decode_trial_record,
        encode_desired,
        encode_diagnostics,
        encode_joint_state,
        encode_reference,
        encode_trial_record,
        ns_to_stamp,
        stamp_to_ns,
    )
    from .topics import (  # noqa: F401
        DESIRED_TOPIC,
        DIAGNOSTICS_TOPIC,
        ILC_NODE_NAME,
        JOINT_STATES_ACK_WAIT_S,
        JOINT_STATES_TOPIC,
        LOOP_TOPICS,
        PER_TRIAL_WRITER_DEPTH,
        PLANT_NODE_NAME,
        RECORDER_NODE_NAME,
        REFERENCE_TOPIC,
        RUNNER_NODE_NAME,
        SUBSCRIBER_DEPTH,
        TRIAL_RECORD_TOPIC,
        desired_qos,
        diagnostics_qos,
        joint_states_qos,
        lossless,
        normalize_namespace,
        qualified,
        reference_qos,
        split_loop_topic,
        trial_record_qos,
    )

_CODECS = (
    "DIAGNOSTIC_NAME",
    "MEASURED_SIGNALS",
    "TRIAL_SIGNALS",
    "JointSample",
    "Reference",
    "TrialDiagnostics",
    "TrialRecord",
    "decode_desired",
    "decode_diagnostics",
    "decode_joint_state",
    "decode_reference",
    "decode_trial_record",
    "encode_desired",
    "encode_diagnostics",
    "encode_joint_state",
    "encode_reference",
    "encode_trial_record",
    "ns_to_stamp",
    "stamp_to_ns",
)
_TOPICS = (
    "DESIRED_TOPIC",
    "DIAGNOSTICS_TOPIC",
    "ILC_NODE_NAME",
    "JOINT_STATES_ACK_WAIT_S",
    "JOINT_STATES_TOPIC",
    "LOOP_TOPICS",
    "PER_TRIAL_WRITER_DEPTH",
    "PLANT_NODE_NAME",
    "RECORDER_NODE_NAME",
    "REFERENCE_TOPIC",
    "RUNNER_NODE_NAME",
    "SUBSCRIBER_DEPTH",
    "TRIAL_RECORD_TOPIC",
    "desired_qos",
    "diagnostics_qos",
    "joint_states_qos",
    "lossless",
    "normalize_namespace",
    "qualified",
    "reference_qos",
    "split_loop_topic",
    "trial_record_qos",
)


def __getattr__(name: str) -> Any:
    module = "codecs" if name in _CODECS else "topics" if name in _TOPICS else None
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


__all__ = ["ContractError", "ErrorKind", *_CODECS, *_TOPICS]
