"""Topic names and QoS profiles of the ilc_qp_ros topic contract.

| topic                | type                           | QoS                                   |
|----------------------|--------------------------------|---------------------------------------|
| ``/ilc/reference``   | std_msgs/Float64MultiArray     | reliable, transient local, depth 1    |
| ``/ilc/desired``     | std_msgs/Float64MultiArray     | reliable, transient local, depth 1    |
| ``/joint_states``    | sensor_msgs/JointState         | reliable, volatile, depth >= samples  |
| ``/sim_plant/trial`` | std_msgs/Float64MultiArray     | reliable, volatile, depth 10          |
| ``/diagnostics``     | diagnostic_msgs/DiagnosticArray| reliable, volatile, depth 10 (default)|

Depths are the writers'; readers of the per-trial topics keep ``SUBSCRIBER_DEPTH``.

The reference is latched (transient local, depth 1) so that a plant that starts
late, or restarts, still receives the latest reference. Every reference carries
the trial index it is meant for; the plant echoes it in its per-trial record, so
the ILC pairs each trial with the reference that produced it.

Trial indices: the plant runs a reference only if its index is above the last one it
accepted (a stale or duplicate index is refused), except trial index 0, which always
starts a new learning run (an ILC that restarted without saved state): the plant accepts
it and resets its index history. An ILC that resumes from saved state publishes its
saved reference under a new index (one above the last it may have published), never
an index the plant may already have run.
"""

from __future__ import annotations

from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
)

REFERENCE_TOPIC = "/ilc/reference"
DESIRED_TOPIC = "/ilc/desired"
JOINT_STATES_TOPIC = "/joint_states"
TRIAL_RECORD_TOPIC = "/sim_plant/trial"
DIAGNOSTICS_TOPIC = "/diagnostics"

#: Default ROS node names of the two nodes and the recorder.
ILC_NODE_NAME = "ilc"
PLANT_NODE_NAME = "sim_plant"
RECORDER_NODE_NAME = "trial_recorder"


def _reliable(depth: int, durability: DurabilityPolicy) -> QoSProfile:
    if depth < 1:
        raise ValueError(f"QoS depth must be >= 1, got {depth}")
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=int(depth),
        reliability=ReliabilityPolicy.RELIABLE,
        durability=durability,
    )


#: Queue depth a subscriber keeps for the per-trial topics (reference, desired, trial record,
#: diagnostics). Depth is not part of QoS matching: a deeper reader queue than the writer's
#: only means that a flood of other messages cannot push the one good message out before
#: the node takes it.
SUBSCRIBER_DEPTH = 1000


def reference_qos(depth: int = 1) -> QoSProfile:
    """QoS of ``/ilc/reference``: reliable, transient local, depth 1 (latched); subscribers pass a deeper ``depth``."""
    return _reliable(depth, DurabilityPolicy.TRANSIENT_LOCAL)


def desired_qos(depth: int = 1) -> QoSProfile:
    """QoS of ``/ilc/desired``: reliable, transient local, depth 1 (latched); subscribers pass a deeper ``depth``."""
    return _reliable(depth, DurabilityPolicy.TRANSIENT_LOCAL)


def joint_states_qos(samples_per_trial: int) -> QoSProfile:
    """QoS of ``/joint_states``: reliable, volatile, depth >= one trial's samples.

    The plant's writer keeps one trial (p + 1 samples) and, when anyone subscribes, paces
    the stream (``joint_states_rate``) and waits after each trial until every subscriber
    has acknowledged it, so a reader that takes that many messages per second loses none.
    Fast DDS keeps at most 5000 unread samples per reader whatever the depth.

    Args:
        samples_per_trial: messages published per trial (p + 1 with the initial sample).
    """
    return _reliable(max(int(samples_per_trial), 10), DurabilityPolicy.VOLATILE)


def trial_record_qos(depth: int = 10) -> QoSProfile:
    """QoS of ``/sim_plant/trial``: reliable, volatile, depth 10; subscribers pass a deeper ``depth``."""
    return _reliable(depth, DurabilityPolicy.VOLATILE)


def diagnostics_qos(depth: int = 10) -> QoSProfile:
    """QoS of ``/diagnostics``: the ROS default (reliable, volatile, depth 10); subscribers pass a deeper ``depth``."""
    return _reliable(depth, DurabilityPolicy.VOLATILE)
