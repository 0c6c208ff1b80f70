"""Topic names and QoS profiles of the ilc_qp_ros topic contract.

| topic               | type                           | QoS                                   |
|---------------------|--------------------------------|---------------------------------------|
| ``ilc/reference``   | std_msgs/Float64MultiArray     | reliable, transient local, depth 1    |
| ``ilc/desired``     | std_msgs/Float64MultiArray     | reliable, transient local, depth 1    |
| ``joint_states``    | sensor_msgs/JointState         | reliable, volatile, depth >= samples  |
| ``sim_plant/trial`` | std_msgs/Float64MultiArray     | reliable, volatile, depth 100         |
| ``/diagnostics``    | diagnostic_msgs/DiagnosticArray| reliable, volatile, depth 100         |

Depths are the writers'. Readers of the per-trial topics keep every message until they take
it (:func:`lossless`: KEEP_ALL), so a flood of other messages on the same topic, or a reader
that falls behind, never pushes the one good message out of the queue. The
writers of the per-trial record and the diagnostics keep ``PER_TRIAL_WRITER_DEPTH`` messages
(depth is not part of QoS matching, so readers with the ROS default depth 10 still match): a
reliable writer can resend only what it still holds, and on a busy machine a message lost in
transit is asked for again only at the next heartbeat, by which time a loop at full speed has
published more than 10 others (three loops and one reader lost 2 of 36 diagnostics so).

Names: the four topics of one learning loop are relative, so they resolve in the node's
namespace: ``--ros-args -r __ns:=/robot1`` moves a robot's whole loop to
``/robot1/ilc/reference``, ``/robot1/joint_states``, ... and several loops share one ROS
graph; a remapping (``-r ilc/reference:=/cell3/ref``) still moves a single topic.
``/diagnostics`` stays absolute, as ROS convention has it; every status the project
publishes names the publishing node's namespace (key ``namespace``), so a reader tells
the loops apart. :func:`qualified` gives a loop topic's full name in a namespace and
:func:`split_loop_topic` the namespace and contract name of a full name (bags, reports).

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

REFERENCE_TOPIC = "ilc/reference"
DESIRED_TOPIC = "ilc/desired"
JOINT_STATES_TOPIC = "joint_states"
TRIAL_RECORD_TOPIC = "sim_plant/trial"
DIAGNOSTICS_TOPIC = "/diagnostics"
#: The relative topics of one learning loop (each robot's, in its namespace).
LOOP_TOPICS: tuple[str, ...] = (REFERENCE_TOPIC, DESIRED_TOPIC, JOINT_STATES_TOPIC, TRIAL_RECORD_TOPIC)

#: Default ROS node names of the two nodes, the recorder and the trial runner.
ILC_NODE_NAME = "ilc"
PLANT_NODE_NAME = "sim_plant"
RECORDER_NODE_NAME = "trial_recorder"
RUNNER_NODE_NAME = "trial_runner"


def normalize_namespace(namespace: str) -> str:
    """``robot1``, ``/robot1/`` -> ``/robot1``; ``""`` and ``/`` -> ``/`` (the root namespace)."""
    parts = [p for p in str(namespace).split("/") if p]
    return "/" + "/".join(parts)


def qualified(name: str, namespace: str = "/") -> str:
    """The fully qualified name of topic ``name`` for a node in ``namespace``, as ROS resolves it.

    An absolute name (``/diagnostics``) stays as it is; a relative one is put under the
    namespace: ``qualified(REFERENCE_TOPIC, "/robot1")`` is ``/robot1/ilc/reference``.
    """
    if name.startswith("/"):
        return name
    ns = normalize_namespace(namespace)
    return (ns if ns != "/" else "") + "/" + name


def split_loop_topic(topic: str) -> tuple[str, str] | None:
    """``(namespace, contract name)`` of a fully qualified loop topic, or None for any other topic.

    ``/robot1/ilc/reference`` -> ``("/robot1", "ilc/reference")``; ``/joint_states`` ->
    ``("/", "joint_states")``. A name without the leading slash counts as in the root namespace.
    """
    full = topic if topic.startswith("/") else "/" + topic
    for name in LOOP_TOPICS:
        if full == "/" + name or full.endswith("/" + name):
            return normalize_namespace(full[: -len(name) - 1]), name
    return None


def _reliable(depth: int, durability: DurabilityPolicy) -> QoSProfile:
    if depth < 1:
        raise ValueError(f"QoS depth must be >= 1, got {depth}")
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=int(depth),
        reliability=ReliabilityPolicy.RELIABLE,
        durability=durability,
    )


#: Queue depth of the readers of streams (the robot's commands and joint states in streaming
#: mode), whose messages come at the control rate: room for a burst.
SUBSCRIBER_DEPTH = 1000


def lossless(qos: QoSProfile) -> QoSProfile:
    """A reader's QoS for a per-trial topic: ``qos`` with KEEP_ALL history.

    History is not part of QoS matching. A KEEP_LAST reader that falls ``depth`` messages
    behind (a flood of malformed messages on the topic, a starved process) drops the oldest
    unread ones, the one good message among them, and still acknowledges them. A KEEP_ALL
    reader drops nothing: with its history full (Fast DDS keeps at most 5000 unread samples
    per reader) it withholds acknowledgement, and a reliable writer sends again what it still
    holds (the per-trial writers keep 1 or ``PER_TRIAL_WRITER_DEPTH``).
    """
    return QoSProfile(history=HistoryPolicy.KEEP_ALL, depth=qos.depth, reliability=qos.reliability,
                      durability=qos.durability)


def reference_qos(depth: int = 1) -> QoSProfile:
    """QoS of ``/ilc/reference``: reliable, transient local, depth 1 (latched); readers: :func:`lossless`."""
    return _reliable(depth, DurabilityPolicy.TRANSIENT_LOCAL)


def desired_qos(depth: int = 1) -> QoSProfile:
    """QoS of ``/ilc/desired``: reliable, transient local, depth 1 (latched); readers: :func:`lossless`."""
    return _reliable(depth, DurabilityPolicy.TRANSIENT_LOCAL)


#: Longest the plant waits after a trial, before it publishes the trial's record, for every
#: ``/joint_states`` subscriber to acknowledge the trial's samples (sim_plant.acks), s. A reader of
#: the record must allow for it: the ILC's automatic ``record_timeout`` adds it.
JOINT_STATES_ACK_WAIT_S = 5.0


def joint_states_qos(samples_per_trial: int) -> QoSProfile:
    """QoS of ``/joint_states``: reliable, volatile, depth >= one trial's samples.

    The plant's writer keeps one trial (p + 1 samples) and, when anyone subscribes, paces
    the stream (``joint_states_rate``) and waits after each trial until every subscriber
    has acknowledged it. A reliable reader acknowledges a sample once it is in its history,
    not once it is taken: a KEEP_LAST reader that falls ``depth`` samples behind drops the
    oldest unread ones and still acknowledges. A KEEP_ALL reader (the recorder's,
    :func:`lossless`) drops nothing: with its history full (Fast DDS keeps at most 5000 unread
    samples per reader) it withholds acknowledgement, and the plant's wait turns into
    back-pressure instead of loss.

    Args:
        samples_per_trial: messages published per trial (p + 1 with the initial sample).
    """
    return _reliable(max(int(samples_per_trial), 10), DurabilityPolicy.VOLATILE)


#: History kept by the writers of the per-trial record and the diagnostics (module docstring).
PER_TRIAL_WRITER_DEPTH = 100


def trial_record_qos(depth: int = PER_TRIAL_WRITER_DEPTH) -> QoSProfile:
    """QoS of ``sim_plant/trial``: reliable, volatile, depth 100; readers: :func:`lossless`."""
    return _reliable(depth, DurabilityPolicy.VOLATILE)


def diagnostics_qos(depth: int = PER_TRIAL_WRITER_DEPTH) -> QoSProfile:
    """QoS of ``/diagnostics``: reliable, volatile (as ROS's default), depth 100; readers: :func:`lossless`."""
    return _reliable(depth, DurabilityPolicy.VOLATILE)
