"""ament_python package ilc_qp_ros_msgs_py: everything is declared in setup.cfg (colcon's ament_python build
runs this file; pip reads setup.cfg through it)."""

from setuptools import setup

setup()
