"""ament_python package ilc_qp_ros.

Installs the same way with ``colcon build`` and with ``pip install``: the ament
index marker and package.xml go to ``share/``, and every executable is shipped
both as a console script (``bin/``) and as a file under ``lib/ilc_qp_ros/``, which
is where ``ros2 run ilc_qp_ros EXE`` looks.
"""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "ilc_qp_ros"
EXECUTABLES = ["ilc_node", "trial_recorder", "trial_runner", "ilc_report", "ilc_identify"]

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "tests"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", sorted(glob("config/*.yaml") + glob("config/*.csv"))),
        (f"lib/{PACKAGE}", [f"scripts/{exe}" for exe in EXECUTABLES]),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="ilc_qp_ros maintainers",
    maintainer_email="maintainers@ilc-qp-ros.invalid",
    description="Iterative learning control that respects actuator limits by solving a quadratic program "
                "between trials (Longman, Mombaur, Panomruttanarug).",
    license="Apache-2.0",
    python_requires=">=3.11",
    entry_points={
        "console_scripts": [
            "ilc_node = ilc_qp_ros.node:main",
            "trial_recorder = ilc_qp_ros.recorder:main",
            "trial_runner = ilc_qp_ros.trial_runner:main",
            "ilc_report = ilc_qp_ros.report:main",
            "ilc_identify = ilc_qp_ros.identify:main",
        ],
    },
)
