"""ament_python package sim_plant: everything is declared in setup.cfg (colcon's ament_python build
runs this file; pip reads setup.cfg through it)."""

from setuptools import setup

setup()
