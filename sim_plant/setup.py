"""ament_python package sim_plant.

Installs the same way with ``colcon build`` and with ``pip install``: the ament
index marker and package.xml go to ``share/``, and every executable is shipped
both as a console script (``bin/``) and as a file under ``lib/sim_plant/``, which
is where ``ros2 run sim_plant EXE`` looks.
"""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "sim_plant"
EXECUTABLES = ["sim_plant_node"]

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "tests"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", sorted(glob("config/*.yaml"))),
        (f"lib/{PACKAGE}", [f"scripts/{exe}" for exe in EXECUTABLES]),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="ilc_qp_ros maintainers",
    maintainer_email="maintainers@ilc-qp-ros.invalid",
    description="Simulated robot (one link, or an n-link planar arm) under digital feedback control with "
                "saturating actuators, publishing joint state every trial.",
    license="Apache-2.0",
    python_requires=">=3.11",
    entry_points={
        "console_scripts": [
            "sim_plant_node = sim_plant.node:main"
        ],
    },
)
