"""Shared by every test: this folder on ``sys.path`` (``scenario``), the reference scenario as fixtures.

``tests/core/`` needs no ROS; ``tests/ros/conftest.py`` sets the project's ROS networking
environment and holds the ROS fixtures.
"""

from __future__ import annotations

import os

import pytest
from hypothesis import settings
from threadpoolctl import threadpool_limits

# Property tests draw the same examples on every run (derandomize: a seed from each test's
# own code), so that the suite, which CI runs as a gate, passes or fails alike on every
# machine; `HYPOTHESIS_PROFILE=explore make test` draws new ones (how a property test once
# found a trajectory that its tolerance, a fixed 1e-10, refused).
settings.register_profile("repeatable", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "repeatable"))

# BLAS/LAPACK on one thread, here and in every process a test starts: with OpenBLAS's two
# threads on two cores that other work keeps busy, a dense LU of 150-300 unknowns took
# 25-330 ms instead of 0.2-1 ms (the threads wait for each other), which made the exact
# solves of tests/oracle_qp.py alone take 40 s per scenario. The tests pass either way.
os.environ["OPENBLAS_NUM_THREADS"] = "1"
threadpool_limits(1, user_api="blas")

import scenario  # noqa: E402


@pytest.fixture(scope="session")
def reference_lifted():
    """The core's lifting of the reference loop, p = 100 (shared: do not modify)."""
    return scenario.core_model(scenario.P)


@pytest.fixture(scope="session")
def reference_trajectory():
    """The scenario's Section VII desired trajectory (feasible: its torque rides +/-115 N m)."""
    return scenario.desired(scenario.P)
