"""ament_python package definition for deltasync_ros (also installable with plain pip)."""

import os
from glob import glob

from setuptools import find_packages, setup

package_name = "deltasync_ros"


def _version():
    namespace = {}
    with open(os.path.join(package_name, "__init__.py"), encoding="utf-8") as handle:
        for line in handle:
            if line.startswith("__version__"):
                exec(line, namespace)
    return namespace["__version__"]


setup(
    name=package_name,
    version=_version(),
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config/paper", sorted(glob("config/paper/*.yaml"))),
    ],
    package_data={package_name: ["py.typed"]},
    install_requires=["setuptools", "numpy", "scipy", "networkx", "mcap", "pyyaml", "matplotlib"],
    zip_safe=True,
    maintainer="deltasync_ros developers",
    maintainer_email="deltasync-ros@example.org",
    description=(
        "Scale-free delta-level coherent output synchronization with adaptive protocols, "
        "as a distributed ROS 2 system."
    ),
    license="Apache-2.0",
    tests_require=["pytest"],
    entry_points={
        "console_scripts": [
            "deltasync = deltasync_ros.cli.main:main",
            "agent_node = deltasync_ros.ros.agent_node:main",
            "supervisor_node = deltasync_ros.ros.supervisor_node:main",
        ],
    },
)
