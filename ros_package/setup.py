"""ament_python description of unpose_ros for a colcon workspace with a full ROS 2 install.

Put (or link) the repository in ``src/``, then ``colcon build --base-paths src/unpose-ros/msg_defs
src/unpose-ros/ros_package``; the nodes then run as ``ros2 run unpose_ros tracking_node`` and the graph
as ``ros2 launch unpose_ros unpose.launch.py``. The Python code is the repository's (one level up).
"""  # noqa: INP001

from pathlib import Path

from setuptools import find_packages, setup

REPO = Path(__file__).resolve().parent.parent
NODES = ("prior", "mapping", "tracking", "backend")

setup(
    name="unpose_ros",
    version="0.1.0",
    package_dir={"": str(REPO)},
    packages=find_packages(where=str(REPO), include=["unpose_core*", "unpose_ros*"]),
    package_data={"unpose_ros": ["params/*.yaml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/unpose_ros"]),
        ("share/unpose_ros", ["package.xml"]),
        ("share/unpose_ros/launch", [str(REPO / "launch" / "unpose.launch.py")]),
        ("share/unpose_ros/config", [str(REPO / "unpose_ros" / "params" / "unpose.yaml")]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    entry_points={"console_scripts": [f"{n}_node = unpose_ros.nodes.{n}_node:main" for n in NODES]
                  + ["unpose = unpose_ros.cli:main"]},
)
