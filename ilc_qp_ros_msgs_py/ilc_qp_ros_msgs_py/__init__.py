"""The ilc_qp_ros topic contract: names, QoS profiles and codecs over standard messages.

Pure Python over std_msgs, sensor_msgs and diagnostic_msgs, so every ROS tool can
read the traffic. See :mod:`.topics` for the topic table and :mod:`.codecs` for
the array layouts.
"""

from .codecs import (
    DIAGNOSTIC_NAME,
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
from .errors import ContractError
from .topics import (
    DESIRED_TOPIC,
    DIAGNOSTICS_TOPIC,
    ILC_NODE_NAME,
    JOINT_STATES_TOPIC,
    PLANT_NODE_NAME,
    RECORDER_NODE_NAME,
    REFERENCE_TOPIC,
    TRIAL_RECORD_TOPIC,
    desired_qos,
    diagnostics_qos,
    joint_states_qos,
    reference_qos,
    trial_record_qos,
)

__all__ = [
    "ContractError",
    "DESIRED_TOPIC",
    "DIAGNOSTICS_TOPIC",
    "DIAGNOSTIC_NAME",
    "ILC_NODE_NAME",
    "JOINT_STATES_TOPIC",
    "JointSample",
    "PLANT_NODE_NAME",
    "RECORDER_NODE_NAME",
    "REFERENCE_TOPIC",
    "Reference",
    "TRIAL_RECORD_TOPIC",
    "TRIAL_SIGNALS",
    "TrialDiagnostics",
    "TrialRecord",
    "decode_desired",
    "decode_diagnostics",
    "decode_joint_state",
    "decode_reference",
    "decode_trial_record",
    "desired_qos",
    "diagnostics_qos",
    "encode_desired",
    "encode_diagnostics",
    "encode_joint_state",
    "encode_reference",
    "encode_trial_record",
    "joint_states_qos",
    "ns_to_stamp",
    "reference_qos",
    "stamp_to_ns",
    "trial_record_qos",
]
