"""Run nodes: one per process (``unpose node tracking``), or several composed in one process.

``unpose node all`` / ``unpose node prior mapping`` compose them in one process.

The executor is rclpy's events executor (``--executor events``, the default): it dispatches from C++
without rebuilding a wait set in Python on every message. The Python MultiThreadedExecutor
(``--executor threads``) spent 65 % of the tracking node's GIL time on that rebuild at 30 Hz (issue
17, py-spy ``--gil``), time the frames' tracking waited for. The events executor runs callbacks one
at a time on one thread, so every callback here only converts or queues; the work is on workers.

Each node's heavy work runs on its own worker thread, so the executor threads only move messages.

Shutdown (the Jazzy pattern, without its race): rclpy's own signal handlers shut the context down
from inside the signal, while the executor may still be building a wait set on it ("RCLError:
failed to initialize wait set: the given context is not valid", exit 1; issue 18, case 8). Here
rclpy installs no handler; ours only sets a flag. The main thread spins in short slices, sees the
flag, leaves the loop, shuts the executor down and lets its callbacks finish, then destroys the
nodes (workers are told to cancel, then joined) and only then shuts rclpy down. SIGINT and SIGTERM
both end with exit 0; a second signal while shutting down exits at once (1).
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
from importlib import import_module
from typing import TYPE_CHECKING

import rclpy
from rclpy._rclpy_pybind11 import RCLError
from rclpy.exceptions import ParameterException
from rclpy.executors import Executor, ExternalShutdownException, MultiThreadedExecutor
from rclpy.experimental import EventsExecutor
from rclpy.signals import SignalHandlerOptions

from unpose_core.errors import UnposeError

if TYPE_CHECKING:
    from collections.abc import Sequence

    from unpose_ros.nodes.base import UnposeNode

NODES: dict[str, tuple[str, str]] = {
    "prior": ("unpose_ros.nodes.prior_node", "PriorNode"),
    "mapping": ("unpose_ros.nodes.mapping_node", "MappingNode"),
    "tracking": ("unpose_ros.nodes.tracking_node", "TrackingNode"),
    "backend": ("unpose_ros.nodes.backend_node", "BackendNode"),
    "segmenter": ("unpose_ros.nodes.segmenter_node", "SegmenterNode"),
}
"""Node name -> (module, class); the launcher starts them in this order."""
DEFAULT_NODES: tuple[str, ...] = ("prior", "mapping", "tracking", "backend")
"""The graph that ``unpose node all`` and ``unpose launch`` start; the segmenter is opt-in (``--segmenter``)."""


def node_class(name: str) -> type[UnposeNode]:
    """Return the class of a node by its short name."""
    module, cls = NODES[name]
    return getattr(import_module(module), cls)  # type: ignore[no-any-return]


EXECUTORS = ("events", "threads")
"""``--executor`` choices: rclpy's events executor, or its Python MultiThreadedExecutor."""


def make_executor(kind: str, nodes: int) -> Executor:
    """The executor the nodes spin on (see the module docstring)."""
    if kind == "events":
        return EventsExecutor()
    if kind == "threads":
        return MultiThreadedExecutor(num_threads=max(2, 2 * nodes))
    msg = f"executor must be one of {', '.join(EXECUTORS)}, not {kind!r}"
    raise ValueError(msg)


def run(names: Sequence[str], argv: Sequence[str] | None = None, executor_kind: str = "events") -> int:
    """Create the named nodes in one process and spin them until SIGINT/SIGTERM.

    ``argv`` holds ROS arguments (``--ros-args -p x:=1 --params-file f.yaml -r a:=b``); None = sys.argv.
    Returns 0 on a clean shutdown, 2 when a node cannot start (bad parameter, missing file).
    """
    args = list(sys.argv if argv is None else ["unpose_node", *argv])
    stop = _install_signal_handlers()
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    nodes: list[UnposeNode] = []
    executor = make_executor(executor_kind, len(names))
    rc = 0
    try:
        for name in names:
            if stop.is_set():
                break
            nodes.append(node_class(name)())
            executor.add_node(nodes[-1])
        while not stop.is_set() and executor.context.ok():
            executor.spin_once(timeout_sec=SPIN_SLICE_S)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RCLError:
        if not stop.is_set() and executor.context.ok():
            raise
    except (ParameterException, UnposeError, ValueError, OSError) as err:
        print(f"unpose node: cannot start {', '.join(names)}: {type(err).__name__}: {err}",  # noqa: T201
              file=sys.stderr)
        rc = 2
    finally:
        _shutdown(executor, nodes)
    return rc


SPIN_SLICE_S = 0.1
"""Longest wait of one spin slice: how soon a signal is noticed (the executor needs no waking)."""


def _install_signal_handlers() -> threading.Event:
    """SIGINT/SIGTERM set the returned flag; a second one exits at once (a shutdown that hangs)."""
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        if stop.is_set():
            os._exit(1)
        stop.set()
        print(f"unpose node: {signal.Signals(signum).name}, shutting down", file=sys.stderr, flush=True)  # noqa: T201

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, on_signal)
        signal.signal(signal.SIGTERM, on_signal)
    return stop


def _shutdown(executor: Executor, nodes: list[UnposeNode]) -> None:
    """Executor first (and its running callbacks), then the nodes and their workers, then rclpy."""
    executor.shutdown(timeout_sec=5)
    # rclpy's shutdown does not wait for callbacks already handed to the thread pool (private, hence getattr).
    pool = getattr(executor, "_executor", None)
    if pool is not None:
        pool.shutdown(wait=True, cancel_futures=True)
    for node in nodes:
        node.cancel_work()  # every worker at once, before the joins one after the other
    for node in nodes:
        node.destroy_node()
    rclpy.try_shutdown()
    if any(node.workers_alive for node in nodes):
        # A worker stuck in native code (torch) past its join timeout would abort the interpreter at exit
        # ("terminate called without an active exception", exit -6): leave without finalising threads.
        print("unpose node: a worker did not stop in time; exiting without waiting for it",  # noqa: T201
              file=sys.stderr, flush=True)
        sys.stdout.flush()
        os._exit(0)


def main(argv: Sequence[str] | None = None) -> int:
    """``unpose node NAME... [--ros-args ...]``; ``all`` = the four pipeline nodes composed in one process."""
    args = list(sys.argv[1:] if argv is None else argv)
    ros_args = args[args.index("--ros-args"):] if "--ros-args" in args else []
    own = args[: len(args) - len(ros_args)]
    p = argparse.ArgumentParser(prog="unpose node", description=__doc__,
                                epilog="ROS arguments follow --ros-args, e.g. --ros-args --params-file "
                                       "unpose_ros/params/unpose.yaml -r /camera/camera/color/image_raw:=/rgb")
    p.add_argument("names", nargs="+", choices=[*NODES, "all"], help="nodes to run in this process")
    p.add_argument("--executor", choices=EXECUTORS, default="events",
                   help="events = rclpy's C++ events executor; threads = the Python MultiThreadedExecutor")
    a = p.parse_args(own)
    return run(list(DEFAULT_NODES) if "all" in a.names else a.names, ros_args, a.executor)


if __name__ == "__main__":
    sys.exit(main())
