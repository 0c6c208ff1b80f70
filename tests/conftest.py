"""Shared by every test: this folder on ``sys.path`` (``scenario``), the reference scenario as fixtures.

``tests/core/`` needs no ROS; ``tests/ros/conftest.py`` sets the project's ROS networking
environment and holds the ROS fixtures.
"""

from __future__ import annotations

import pytest

import scenario


@pytest.fixture(scope="session")
def reference_lifted():
    """The core's lifting of the reference loop, p = 100 (shared: do not modify)."""
    return scenario.core_model(scenario.P)


@pytest.fixture(scope="session")
def reference_trajectory():
    """The scenario's Section VII desired trajectory (feasible: its torque rides +/-115 N m)."""
    return scenario.desired(scenario.P)
