"""ROS 2 launch file for users with a full ROS install (``ros2 launch launch/unpose.launch.py``).

Arguments: ``params`` (parameter YAML), ``model_dir``, ``composed`` (true = the four nodes in one
process), ``namespace``. Without ROS's launch package, ``unpose launch`` does the same.
"""  # noqa: INP001

from __future__ import annotations

import sys
from pathlib import Path

from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition, UnlessCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from launch import LaunchDescription

PARAMS = Path(__file__).resolve().parents[1] / "unpose_ros" / "params" / "unpose.yaml"
NODES = ("prior", "mapping", "tracking", "backend")


def generate_launch_description() -> LaunchDescription:
    """Four nodes as separate processes, or one composed process."""
    params = LaunchConfiguration("params")
    model_dir = LaunchConfiguration("model_dir")
    composed = LaunchConfiguration("composed")
    namespace = LaunchConfiguration("namespace")
    common = {"namespace": namespace, "parameters": [params, {"model_dir": model_dir}], "output": "screen",
              "emulate_tty": True}
    # The nodes are plain Python modules of the unpose-ros package, run with this interpreter.
    separate = [Node(executable=sys.executable, arguments=["-m", f"unpose_ros.nodes.{name}_node"],
                     name=f"unpose_{name}", condition=UnlessCondition(composed), **common) for name in NODES]
    together = Node(executable=sys.executable, arguments=["-m", "unpose_ros.nodes.runner", *NODES],
                    condition=IfCondition(composed), **common)
    return LaunchDescription([
        DeclareLaunchArgument("params", default_value=str(PARAMS)),
        DeclareLaunchArgument("model_dir", default_value=str(Path.home() / ".local/share/unpose/models")),
        DeclareLaunchArgument("composed", default_value="false"),
        DeclareLaunchArgument("namespace", default_value=""),
        *separate, together,
    ])
