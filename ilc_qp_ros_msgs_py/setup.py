"""ament_python package ilc_qp_ros_msgs_py.

Installs the same way with ``colcon build`` and with ``pip install``: the ament
index marker and package.xml go to ``share/``. The package has no executables.
"""

from setuptools import find_packages, setup

PACKAGE = "ilc_qp_ros_msgs_py"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "tests"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="ilc_qp_ros maintainers",
    maintainer_email="maintainers@ilc-qp-ros.invalid",
    description="Topic contract of ilc_qp_ros: topic names, QoS profiles and numpy codecs over standard "
                "ROS 2 messages.",
    license="Apache-2.0",
    python_requires=">=3.11",
)
