"""Two nodes in two processes exchange a message over DDS under the project's settings."""

from __future__ import annotations

import os
import subprocess
import sys

import ros_helpers


def test_two_processes_exchange_a_reference(processes):
    peer = str(ros_helpers.REPO / "tests" / "ros" / "dds_peer.py")
    processes.start("talker", [sys.executable, peer, "talk"])
    listener = subprocess.run(
        [sys.executable, peer, "listen"], capture_output=True, text=True, timeout=60, env=ros_helpers.ros_env()
    )
    assert listener.returncode == 0, listener.stderr[-2000:]
    assert "received reference" in listener.stdout
    # this module's domain (ros_helpers.DOMAIN_OFFSETS), not the run's base: the children talked in it
    assert os.environ["ROS_DOMAIN_ID"] == str(ros_helpers.run_domain(3)) == str(ros_helpers.BASE_DOMAIN_ID + 3)


def test_in_process_nodes_exchange_under_one_executor(ros_context, executor):
    import numpy as np
    import rclpy
    from std_msgs.msg import Float64MultiArray

    from ilc_qp_ros_msgs_py import REFERENCE_TOPIC, decode_reference, encode_reference, reference_qos

    a = rclpy.create_node("a", context=ros_context)
    b = rclpy.create_node("b", context=ros_context)
    executor.add_node(a)
    executor.add_node(b)
    got = []
    b.create_subscription(Float64MultiArray, REFERENCE_TOPIC, lambda m: got.append(decode_reference(m)),
                          reference_qos())
    pub = a.create_publisher(Float64MultiArray, REFERENCE_TOPIC, reference_qos())
    pub.publish(encode_reference(5, np.array([1.0, 2.0])))
    result = ros_helpers.spin_until(executor, lambda: bool(got), 10.0, "reference delivered")
    assert result, str(result)
    assert got[0].trial_index == 5
    np.testing.assert_array_equal(got[0].values, [1.0, 2.0])
