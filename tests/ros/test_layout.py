"""The installed layout is what `ros2 run` needs: ament index, share/, lib/<pkg>/<exe>."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from ament_index_python.packages import get_package_prefix, get_package_share_directory

import ros_helpers

EXECUTABLES = {
    "ilc_qp_ros_msgs_py": [],
    "sim_plant": ["sim_plant_node"],
    "ilc_qp_ros": ["ilc_node", "trial_recorder", "trial_runner", "ilc_report", "ilc_identify"],
}


@pytest.mark.parametrize("pkg", sorted(EXECUTABLES))
def test_package_is_in_the_ament_index(pkg):
    prefix = Path(get_package_prefix(pkg))
    assert prefix == Path(sys.prefix), f"{pkg} found under {prefix}, expected the venv {sys.prefix}"
    share = Path(get_package_share_directory(pkg))
    xml = (share / "package.xml").read_text()
    assert f"<name>{pkg}</name>" in xml
    assert '<package format="3">' in xml
    assert "<build_type>ament_python</build_type>" in xml


@pytest.mark.parametrize(
    "pkg,exe", [(p, e) for p, exes in sorted(EXECUTABLES.items()) for e in exes]
)
def test_executable_where_ros2_run_looks_and_on_path(pkg, exe):
    lib_exe = Path(get_package_prefix(pkg)) / "lib" / pkg / exe
    assert lib_exe.is_file(), f"missing {lib_exe}"
    assert os.access(lib_exe, os.X_OK), f"{lib_exe} is not executable"
    on_path = shutil.which(exe, path=os.pathsep.join([str(Path(sys.prefix) / "bin"), os.environ.get("PATH", "")]))
    assert on_path, f"console script {exe} not on PATH"
    # Both entries start the program: --help must print usage and exit 0.
    for cmd in ([sys.executable, str(lib_exe), "--help"], [on_path, "--help"]):
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=60, env=ros_helpers.ros_env())
        assert out.returncode == 0, f"{cmd} exited {out.returncode}: {out.stderr[-2000:]}"
        assert "usage" in (out.stdout + out.stderr).lower(), f"{cmd} printed no usage: {out.stdout[-500:]}"


def test_source_packages_have_ament_python_layout():
    for pkg in EXECUTABLES:
        root = ros_helpers.REPO / pkg
        for rel in ("package.xml", "setup.py", "setup.cfg", f"resource/{pkg}", f"{pkg}/__init__.py"):
            assert (root / rel).exists(), f"{pkg}/{rel} missing"


def test_networking_defaults_are_set_for_this_run():
    assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] in ("LOCALHOST", "SUBNET", "OFF", "SYSTEM_DEFAULT")
    assert "ROS_LOCALHOST_ONLY" not in os.environ
    assert 0 <= int(os.environ["ROS_DOMAIN_ID"]) <= 101
