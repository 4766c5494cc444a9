"""Run nodes: one per process (``unpose node tracking``), or several composed in one process.

``unpose node all`` / ``unpose node prior mapping`` compose them on a MultiThreadedExecutor.

Each node's heavy work runs on its own worker thread, so the executor threads only move messages.
SIGINT and SIGTERM end the spin (rclpy's handlers); nodes are destroyed (workers joined) and rclpy
shut down in ``finally``, without a traceback.
"""

from __future__ import annotations

import argparse
import sys
from importlib import import_module
from typing import TYPE_CHECKING

import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor

from unpose_core.errors import UnposeError

if TYPE_CHECKING:
    from collections.abc import Sequence

    from unpose_ros.nodes.base import UnposeNode

NODES: dict[str, tuple[str, str]] = {
    "prior": ("unpose_ros.nodes.prior_node", "PriorNode"),
    "mapping": ("unpose_ros.nodes.mapping_node", "MappingNode"),
    "tracking": ("unpose_ros.nodes.tracking_node", "TrackingNode"),
    "backend": ("unpose_ros.nodes.backend_node", "BackendNode"),
}
"""Node name -> (module, class); the launcher starts them in this order."""


def node_class(name: str) -> type[UnposeNode]:
    """Return the class of a node by its short name."""
    module, cls = NODES[name]
    return getattr(import_module(module), cls)  # type: ignore[no-any-return]


def run(names: Sequence[str], argv: Sequence[str] | None = None) -> int:
    """Create the named nodes in one process and spin them until SIGINT/SIGTERM.

    ``argv`` holds ROS arguments (``--ros-args -p x:=1 --params-file f.yaml -r a:=b``); None = sys.argv.
    Returns 0 on a clean shutdown, 2 when a node cannot start (bad parameter, missing file).
    """
    args = list(sys.argv if argv is None else ["unpose_node", *argv])
    rclpy.init(args=args)
    nodes: list[UnposeNode] = []
    executor = MultiThreadedExecutor(num_threads=max(2, 2 * len(names)))
    rc = 0
    try:
        for name in names:
            nodes.append(node_class(name)())
            executor.add_node(nodes[-1])
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ParameterException, UnposeError, ValueError, OSError) as err:
        print(f"unpose node: cannot start {', '.join(names)}: {type(err).__name__}: {err}",  # noqa: T201
              file=sys.stderr)
        rc = 2
    finally:
        executor.shutdown(timeout_sec=5)
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown()
    return rc


def main(argv: Sequence[str] | None = None) -> int:
    """``unpose node NAME... [--ros-args ...]``; ``all`` = the four nodes composed in one process."""
    args = list(sys.argv[1:] if argv is None else argv)
    ros_args = args[args.index("--ros-args"):] if "--ros-args" in args else []
    own = args[: len(args) - len(ros_args)]
    p = argparse.ArgumentParser(prog="unpose node", description=__doc__,
                                epilog="ROS arguments follow --ros-args, e.g. --ros-args --params-file "
                                       "unpose_ros/params/unpose.yaml -r /camera/camera/color/image_raw:=/rgb")
    p.add_argument("names", nargs="+", choices=[*NODES, "all"], help="nodes to run in this process")
    names = p.parse_args(own).names
    return run(list(NODES) if "all" in names else names, ros_args)


if __name__ == "__main__":
    sys.exit(main())
