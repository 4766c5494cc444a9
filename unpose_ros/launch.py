"""``unpose launch``: start the node graph as separate processes (default) or composed in one.

Every node gets the parameter file (``--params``, default ``unpose_ros/params/unpose.yaml``), the model
directory and any ROS arguments after ``--``. SIGINT and SIGTERM are forwarded to the children (each
in its own process group, so a terminal's Ctrl-C reaches them once, through us); children still alive
after ``--grace`` seconds are killed. With ``--respawn`` a node that dies is started again (as launch's
``respawn=True``); otherwise the first node to fail stops the graph.

The nodes that build and refine models (prior, mapping, backend) run at a lower CPU priority
(``--background-nice``, default 10): on a 2-core robot computer their seconds-long work otherwise
takes the cores the tracking node needs every 33 ms. They still get every idle cycle. Each child leads
its own session, so under autogroup scheduling the niceness is set on its group too
(:func:`set_autogroup_nice`).
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING

from unpose_ros.nodes.runner import DEFAULT_NODES, EXECUTORS, NODES

if TYPE_CHECKING:
    from collections.abc import Sequence
    from types import FrameType

DEFAULT_PARAMS = Path(__file__).resolve().parent / "params" / "unpose.yaml"
BACKGROUND_NODES = frozenset({"prior", "mapping", "backend"})
"""Nodes whose work can wait: model building and refinement, not the per-frame path."""
DEFAULT_MODEL_DIR = Path(os.environ.get("XDG_DATA_HOME", Path.home() / ".local" / "share")) / "unpose" / "models"


def set_autogroup_nice(pid: int, nice: int) -> bool:
    """Give the scheduler autogroup of ``pid`` the niceness ``nice`` (Linux); False where there is none.

    Each child starts its own session, and with autogroup scheduling (``kernel.sched_autogroup_enabled``,
    on in most desktop and many robot kernels) each session is a group that shares the CPU equally with
    the others: a process's own niceness then only ranks it within its group. Measured here: the three
    background nodes at nice 10 and tracking at 0 each got half a core of the two. Raising a group's
    niceness needs no privilege.
    """
    if nice <= 0:
        return False
    try:
        Path(f"/proc/{pid}/autogroup").write_text(f"{nice}\n")
    except OSError:  # no autogroup scheduling, not Linux, or the child already gone
        return False
    return True


@dataclass(frozen=True)
class LaunchConfig:
    """What to start and how."""

    nodes: tuple[str, ...] = DEFAULT_NODES
    """Short node names (prior, mapping, tracking, backend; segmenter with ``--segmenter tabletop``)."""
    composed: bool = False
    """All nodes in one process (MultiThreadedExecutor) instead of one process each."""
    params_file: Path | None = DEFAULT_PARAMS
    """ROS 2 parameter YAML given to every node; None = built-in defaults."""
    model_dir: str = str(DEFAULT_MODEL_DIR)
    """Where mapping saves models and mapping/tracking reload them; empty = no persistence."""
    namespace: str = ""
    """ROS namespace of the nodes (outputs are relative: ``<ns>/unpose/...``)."""
    ros_args: tuple[str, ...] = ()
    """Further ROS arguments for every node (``-r from:=to``, ``-p name:=value``)."""
    grace_s: float = 15.0
    """Seconds children get to exit after SIGINT/SIGTERM before SIGKILL."""
    respawn: bool = False
    """Restart a node that exits unexpectedly."""
    log_dir: Path | None = None
    """Write each process's output to ``<log_dir>/<name>.log`` instead of this terminal."""
    background_nice: int = 10
    """Niceness of the :data:`BACKGROUND_NODES` processes (0 = same priority as tracking; composed: unused)."""
    executor: str = "events"
    """The nodes' rclpy executor (``unpose node --executor``): events or threads."""


@dataclass
class Child:
    """One started process."""

    name: str
    argv: list[str]
    proc: subprocess.Popen[bytes]
    log: IO[bytes] | None = None
    restarts: int = 0
    returncode: int | None = field(default=None)


class Launcher:
    """Starts, watches and stops the graph's processes; a context manager (stops on exit)."""

    def __init__(self, config: LaunchConfig, env: dict[str, str] | None = None) -> None:
        """Prepare (not start) the processes."""
        unknown = [n for n in config.nodes if n not in NODES]
        if unknown:
            msg = f"unknown nodes {unknown}; known: {list(NODES)}"
            raise ValueError(msg)
        if config.params_file is not None and not Path(config.params_file).is_file():
            msg = f"parameter file {config.params_file} does not exist"
            raise ValueError(msg)
        self.config = config
        self.env = dict(os.environ if env is None else env)
        self.env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        self.env.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # spinning OpenMP threads starve other nodes
        self.children: list[Child] = []

    def commands(self) -> dict[str, list[str]]:
        """Process label -> command line."""
        cfg = self.config
        ros = ["--ros-args"]
        if cfg.params_file is not None:
            ros += ["--params-file", str(cfg.params_file)]
        ros += ["-p", f"model_dir:={cfg.model_dir}"] if cfg.model_dir else []
        ros += ["-r", f"__ns:={cfg.namespace}"] if cfg.namespace else []
        ros += list(cfg.ros_args)
        base = [sys.executable, "-m", "unpose_ros.nodes.runner"]
        executor = ["--executor", cfg.executor]
        if cfg.composed:
            return {"composed": [*base, *cfg.nodes, *executor, *ros]}
        # `nice` execs the node (same pid, signals unchanged), so every thread it starts inherits the priority.
        nice = shutil.which("nice") if cfg.background_nice > 0 else None
        return {name: [*([nice, "-n", str(cfg.background_nice)] if nice and name in BACKGROUND_NODES else []),
                       *base, name, *executor, *ros] for name in cfg.nodes}

    def _spawn(self, name: str, argv: list[str]) -> subprocess.Popen[bytes]:
        log = None
        if self.config.log_dir is not None:
            self.config.log_dir.mkdir(parents=True, exist_ok=True)
            log = (self.config.log_dir / f"{name}.log").open("ab")
        proc = subprocess.Popen(argv, env=self.env, stdout=log, stderr=subprocess.STDOUT if log else None,  # noqa: S603
                                start_new_session=True)
        if name in BACKGROUND_NODES and not self.config.composed:
            set_autogroup_nice(proc.pid, self.config.background_nice)
        existing = next((c for c in self.children if c.name == name), None)
        if existing is None:
            self.children.append(Child(name, argv, proc, log))
        else:
            existing.proc, existing.log = proc, log
        return proc

    def start(self) -> None:
        """Start every process."""
        for name, argv in self.commands().items():
            self._spawn(name, argv)

    def poll(self) -> list[Child]:
        """Children that exited since the last poll (respawned ones are running again)."""
        ended = []
        for child in self.children:
            if child.returncode is not None or (rc := child.proc.poll()) is None:
                continue
            print(f"unpose launch: {child.name} exited with {rc}", file=sys.stderr)  # noqa: T201
            if self.config.respawn:
                child.restarts += 1
                time.sleep(1.0)
                self._spawn(child.name, child.argv)
                print(f"unpose launch: restarted {child.name} ({child.restarts})", file=sys.stderr)  # noqa: T201
            else:
                child.returncode = rc
                ended.append(child)
        return ended

    @property
    def running(self) -> bool:
        """True while any child runs."""
        return any(c.proc.poll() is None for c in self.children)

    def stop(self, sig: int = signal.SIGINT) -> dict[str, int]:
        """Send ``sig`` to every child, wait up to ``grace_s``, then kill; returns each exit status."""
        for child in self.children:
            if child.proc.poll() is None:
                child.proc.send_signal(sig)
        deadline = time.monotonic() + self.config.grace_s
        for child in self.children:
            try:
                child.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                print(f"unpose launch: {child.name} ignored {signal.Signals(sig).name}; killing it",  # noqa: T201
                      file=sys.stderr)
                child.proc.kill()
                child.proc.wait()
            child.returncode = child.proc.returncode
            if child.log is not None:
                child.log.close()
        return {c.name: int(c.returncode or 0) for c in self.children}

    def __enter__(self) -> Launcher:  # noqa: PYI034
        """Start."""
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        """Stop whatever still runs."""
        if self.running:
            self.stop()


def build_parser() -> argparse.ArgumentParser:
    """Build the ``unpose launch`` options."""
    p = argparse.ArgumentParser(prog="unpose launch", description=__doc__,
                                epilog="ROS arguments for every node go after --, e.g. -- -r "
                                       "/camera/camera/color/image_raw:=/rgb -p tracking.publish_tf:=false")
    p.add_argument("--nodes", nargs="+", default=list(DEFAULT_NODES), choices=list(NODES))
    p.add_argument("--segmenter", choices=["none", "tabletop"], default="none",
                   help="also start a mask source: tabletop = the built-in depth segmenter (segmenter node)")
    p.add_argument("--composed", action="store_true", help="all nodes in one process")
    p.add_argument("--params", type=Path, default=DEFAULT_PARAMS, help="ROS 2 parameter YAML")
    p.add_argument("--model-dir", default=str(DEFAULT_MODEL_DIR), help="model persistence folder ('' = off)")
    p.add_argument("--namespace", default="")
    p.add_argument("--respawn", action="store_true", help="restart nodes that die")
    p.add_argument("--grace", type=float, default=15.0, help="seconds to wait after SIGINT before SIGKILL")
    p.add_argument("--log-dir", type=Path, default=None, help="per-process log files instead of the terminal")
    p.add_argument("--background-nice", type=int, default=10,
                   help="niceness of prior, mapping and backend (0 = as tracking): tracking gets the cores first")
    p.add_argument("--executor", choices=EXECUTORS, default="events",
                   help="the nodes' rclpy executor: events (C++, the default) or threads (Python)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run the graph until SIGINT/SIGTERM (forwarded) or until a node fails; returns the worst exit code."""
    args = list(sys.argv[1:] if argv is None else argv)
    ros_args = args[args.index("--") + 1:] if "--" in args else []
    own = args[: args.index("--")] if "--" in args else args
    a = build_parser().parse_args(own)
    nodes = [*a.nodes, *(["segmenter"] if a.segmenter == "tabletop" and "segmenter" not in a.nodes else [])]
    cfg = LaunchConfig(tuple(nodes), a.composed, a.params, a.model_dir, a.namespace, tuple(ros_args), a.grace,
                       a.respawn, a.log_dir, a.background_nice, a.executor)
    try:
        launcher = Launcher(cfg)
    except ValueError as err:
        print(f"unpose launch: {err}", file=sys.stderr)  # noqa: T201
        return 2
    received: list[int] = []

    def forward(signum: int, frame: FrameType | None) -> None:  # noqa: ARG001
        received.append(signum)

    signal.signal(signal.SIGINT, forward)
    signal.signal(signal.SIGTERM, forward)
    launcher.start()
    print(f"unpose launch: started {', '.join(launcher.commands())} (pids "  # noqa: T201
          f"{', '.join(str(c.proc.pid) for c in launcher.children)})", file=sys.stderr)
    failed: list[Child] = []
    while not received and not failed and launcher.running:
        failed = [c for c in launcher.poll() if c.returncode != 0]
        time.sleep(0.1)
    codes = launcher.stop(received[0] if received else signal.SIGINT)
    bad = {n: c for n, c in codes.items() if c not in (0, -signal.SIGINT, -signal.SIGTERM)}
    if bad:
        print(f"unpose launch: exit codes {bad}", file=sys.stderr)  # noqa: T201
    return max([abs(c) for c in bad.values()], default=0)


if __name__ == "__main__":
    sys.exit(main())
