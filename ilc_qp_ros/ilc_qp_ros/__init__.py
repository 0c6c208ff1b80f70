"""ilc_qp_ros: iterative learning control that respects actuator limits by solving a QP between trials.

The ROS-free mathematics lives in :mod:`ilc_qp_ros.core`; the ROS 2 nodes import it.
"""
