"""The redistributor and the key-chest simulator, in one namespace, from one parameter file.

    ros2 launch hrudder_ros hrudder.launch.py [namespace:=robot1] [params_file:=my.yaml] [simulator:=false]

For a full ROS 2 install (``launch`` and ``launch_ros`` are not on PyPI; the
venv path starts the same two processes with ``python -m hrudder_ros.demo``).
``params_file`` defaults to the shipped ``config/hrudder.yaml`` (every
parameter with its default); ``simulator:=false`` starts the redistributor
alone, for a robot that publishes ``state_action`` and ``episode_return``
itself.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description() -> LaunchDescription:
    default_params = os.path.join(get_package_share_directory("hrudder_ros"), "config", "hrudder.yaml")
    namespace = LaunchConfiguration("namespace")
    params_file = LaunchConfiguration("params_file")
    return LaunchDescription([
        DeclareLaunchArgument("namespace", default_value="", description="namespace of both nodes and their topics"),
        DeclareLaunchArgument("params_file", default_value=default_params,
                              description="ROS 2 parameter file for both nodes (sections /**/hrudder, /**/keychest_sim)"),
        DeclareLaunchArgument("simulator", default_value="true", description="also start the key-chest simulator"),
        Node(package="hrudder_ros", executable="redistributor", name="hrudder", namespace=namespace,
             parameters=[params_file], output="screen"),
        Node(package="hrudder_ros", executable="keychest_sim", name="keychest_sim", namespace=namespace,
             parameters=[params_file], output="screen", condition=IfCondition(LaunchConfiguration("simulator"))),
    ])
