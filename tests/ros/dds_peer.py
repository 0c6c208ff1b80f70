"""A minimal peer for the two-process DDS smoke test (run as a script).

    python dds_peer.py talk    publishes references 0, 1, 2, ... until killed
    python dds_peer.py listen  waits for a reference, prints its index and exits 0
"""

from __future__ import annotations

import sys

import numpy as np
import rclpy
from std_msgs.msg import Float64MultiArray

from ilc_qp_ros_msgs_py import REFERENCE_TOPIC, decode_reference, encode_reference, reference_qos


def main(role: str) -> int:
    with rclpy.Context() as ctx:
        node = rclpy.create_node(f"smoke_{role}", context=ctx)
        ex = rclpy.executors.SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        if role == "talk":
            pub = node.create_publisher(Float64MultiArray, REFERENCE_TOPIC, reference_qos())
            count = iter(range(10**9))
            node.create_timer(0.05, lambda: pub.publish(encode_reference(next(count), np.arange(4.0))))
            try:
                ex.spin()
            except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
                pass
            return 0
        got: list[int] = []
        node.create_subscription(
            Float64MultiArray, REFERENCE_TOPIC, lambda m: got.append(decode_reference(m).trial_index), reference_qos()
        )
        while not got:
            ex.spin_once(timeout_sec=0.1)
        print(f"received reference {got[0]}", flush=True)
        return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
