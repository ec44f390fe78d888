"""The redistributor and the key-chest simulator, in one namespace, from one parameter file.

    ros2 launch hrudder_ros hrudder.launch.py [namespace:=robot1] [params_file:=my.yaml]
        [simulator:=false] [version:=pomdp-k1-p50-r0]

For a full ROS 2 install (``launch`` and ``launch_ros`` are not on PyPI; the
venv path starts the same two processes with ``python -m hrudder_ros.demo``).
``params_file`` defaults to the shipped ``config/hrudder.yaml`` (every
parameter of both nodes with its default).  With the simulator, the
redistributor is told where the simulator's patterns carry the one-hot
action (``feature_dim``, ``action_slice``, ``n_actions`` of ``version``, over
the file's); ``simulator:=false`` starts the redistributor alone, for a robot
that publishes ``state_action`` and ``episode_return`` itself.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def _nodes(context):
    namespace = LaunchConfiguration("namespace").perform(context)
    params_file = LaunchConfiguration("params_file").perform(context)
    if LaunchConfiguration("simulator").perform(context).lower() not in ("true", "1"):
        return [Node(package="hrudder_ros", executable="redistributor", name="hrudder", namespace=namespace,
                     parameters=[params_file], output="screen")]
    from hrudder_core.envs import make_config  # the workspace's own library

    version = LaunchConfiguration("version").perform(context)
    k = make_config(version).n_features
    encoding = {"feature_dim": k + 2, "action_slice": [k, k + 2], "n_actions": 2}
    return [
        Node(package="hrudder_ros", executable="redistributor", name="hrudder", namespace=namespace,
             parameters=[params_file, encoding], output="screen"),
        Node(package="hrudder_ros", executable="keychest_sim", name="keychest_sim", namespace=namespace,
             parameters=[params_file, {"version": version}], output="screen"),
    ]


def generate_launch_description() -> LaunchDescription:
    default_params = os.path.join(get_package_share_directory("hrudder_ros"), "config", "hrudder.yaml")
    return LaunchDescription([
        DeclareLaunchArgument("namespace", default_value="", description="namespace of both nodes and their topics"),
        DeclareLaunchArgument("params_file", default_value=default_params,
                              description="ROS 2 parameter file for both nodes (sections /**/hrudder, /**/keychest_sim)"),
        DeclareLaunchArgument("simulator", default_value="true", description="also start the key-chest simulator"),
        DeclareLaunchArgument("version", default_value="pomdp-k1-p0-r0", description="the simulator's key-chest version"),
        OpaqueFunction(function=_nodes),
    ])
