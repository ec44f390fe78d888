"""The ament_python build of the ROS 2 package hrudder_ros (``colcon build``).

The library itself is built for pip from the repository's pyproject.toml; this
file builds the same two Python packages (linked here from the repository
root) with the ROS package's executables, launch and parameter files, and
works with the setuptools of Ubuntu 24.04 (68) and older: plain ``setup()``
arguments, no pyproject.toml beside it.
"""

import re
from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = "hrudder_ros"
HERE = Path(__file__).resolve().parent
VERSION = re.search(r"<version>(.+)</version>", (HERE / "package.xml").read_text()).group(1)

setup(
    name=PACKAGE,
    version=VERSION,
    description="Hopfield-RUDDER online reward redistribution for ROS 2",
    license="MIT",
    packages=find_packages(include=["hrudder_core", "hrudder_core.*", "hrudder_ros", "hrudder_ros.*"]),
    package_data={"": ["*.json", "*.csv"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/launch", ["launch/hrudder.launch.py"]),
        (f"share/{PACKAGE}/config", ["config/hrudder.yaml"]),
    ],
    zip_safe=False,
    entry_points={
        "console_scripts": [
            "redistributor = hrudder_ros.node:main",
            "keychest_sim = hrudder_ros.keychest_sim:main",
            "crafting_sim = hrudder_ros.crafting_sim:main",
            "recorder = hrudder_ros.record:main",
            "replay = hrudder_ros.replay:main",
            "demo = hrudder_ros.demo:main",
        ],
    },
)
