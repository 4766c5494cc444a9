"""``unpose replay BAG``: play a rosbag2 into the node graph, record its outputs, score them.

1. The graph is launched (separate processes, or ``--composed``; ``--no-launch`` uses a running one)
   with a fresh model directory in ``--out``.
2. The bag's camera topics are published, in real time (``--rate 1``), faster or slower, or with
   ``--rate 0`` as fast as the graph keeps up: each frame waits for its ObjectArray (and, the first
   time an object appears, for its first model to reach tracking).
3. Every output topic (objects, per-object poses, /tf, fields, clouds, keyframes, poses, markers, node
   stats) is written raw to a new bag ``<out>/bag`` together with the input ground truth.
4. With ground truth (``/unpose/ground_truth/objects``) ADD / ADD-S are printed per object. The
   estimated object frame is the first camera's at the object centre, not the GT model's, so it is
   tied to the GT once, at the first estimate (as the benchmark's reference-view protocol does); model
   points come from ``--models`` (a BOP models folder) or else from the reconstructed cloud. With
   ``--models`` the benchmark's scorer also gives ADD(-S), which uses models_info's symmetries.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import struct
import sys
import tempfile
import threading
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import rclpy
from rclpy.context import Context
from rclpy.executors import Executor, ExternalShutdownException
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import String
from unpose_msgs.msg import GaussianField, ObjectArray, ObjectState

from unpose_core.errors import UnposeError
from unpose_core.io import topics
from unpose_core.io.bags import BagReader, BagWriter
from unpose_core.io.bags import loop_shifts as bag_loop_shifts
from unpose_core.io.messages import pose_to_matrix, stamp_to_ns
from unpose_ros.conversions import matrix_from_pose, point_cloud2_to_arrays
from unpose_ros.launch import DEFAULT_PARAMS, LaunchConfig, Launcher
from unpose_ros.msg_types import message_class
from unpose_ros.nodes.base import latched_qos, reliable_qos
from unpose_ros.nodes.runner import EXECUTORS, NODES
from unpose_ros.replay_scoring import report, score_objects

if TYPE_CHECKING:
    from collections.abc import Sequence

OUTPUTS: dict[str, tuple[str, str]] = {
    "unpose/objects": ("unpose_msgs/msg/ObjectArray", "reliable"),
    "/tf": ("tf2_msgs/msg/TFMessage", "reliable"),
    "unpose/markers": ("visualization_msgs/msg/MarkerArray", "reliable"),
    "unpose/detections": ("vision_msgs/msg/Detection3DArray", "reliable"),
    "unpose/gaussian_fields": ("unpose_msgs/msg/GaussianField", "latched"),
    "unpose/completed_clouds": ("sensor_msgs/msg/PointCloud2", "latched"),
    "unpose/keyframe_poses": ("unpose_msgs/msg/KeyframePoses", "latched"),
    "unpose/prior_views": ("unpose_msgs/msg/PriorViews", "latched"),
    "unpose/keyframes": ("unpose_msgs/msg/Keyframe", "latched"),
    "unpose/keyframe_candidates": ("unpose_msgs/msg/Keyframe", "reliable"),
    **{f"/unpose_{n}/stats": ("std_msgs/msg/String", "latched") for n in NODES},
}
"""Recorded topics (relative ones resolve in the replay node's namespace) and their QoS."""


@dataclass(frozen=True)
class ReplayConfig:
    """One replay."""

    bag: Path
    out: Path
    """Output folder: ``bag/`` (recording), ``models/``, ``results.json``, ``logs/``."""
    rate: float = 1.0
    """Playback speed factor; 0 = lockstep (as fast as the graph keeps up)."""
    models: Path | None = None
    """BOP models folder for ADD / ADD-S (else the reconstruction)."""
    launch: bool = True
    composed: bool = False
    params_file: Path | None = DEFAULT_PARAMS
    namespace: str = ""
    frame_timeout_s: float = 30.0
    """Lockstep: longest wait for one frame's ObjectArray."""
    init_timeout_s: float = 120.0
    """Lockstep: longest wait for an object's first model."""
    max_frames: int = 0
    """Play only the first frames (0 = all)."""
    loops: int = 1
    """Play the frames this many times, each pass restamped after the last (a longer stream: the camera
    jumps back to the start between passes); the ground truth is restamped with them and scores every pass."""
    time_budget_s: float = 0.0
    """Stop playing new frames after this long (0 = no limit); the rest count as ``skipped``."""
    storage: str = "mcap"
    ros_args: tuple[str, ...] = ()
    background_nice: int = 10
    """Niceness of the model-building nodes (``unpose launch --background-nice``)."""
    executor: str = "events"
    """The nodes' rclpy executor (``unpose launch --executor``)."""


class Replay(Node):
    """Publishes the bag's frames and records the graph's outputs (one node, spun on a thread)."""

    def __init__(self, cfg: ReplayConfig, bag: BagReader, writer: BagWriter, context: Context) -> None:
        """Create publishers for the bag's camera topics and raw subscriptions for the outputs."""
        super().__init__("unpose_replay", context=context, namespace=cfg.namespace or None)
        self.cfg, self.writer = cfg, writer
        self.lock = threading.Condition()
        self.frame_topics = [t for t in topics.FrameTopics().resolve(bag.topics).as_tuple() if t in bag.topics]
        self.pubs = {t: self.create_publisher(message_class(bag.topics[t][0]), t, reliable_qos(10))
                     for t in self.frame_topics}
        self.objects: dict[int, dict[int, tuple[np.ndarray, int, int]]] = {}
        """stamp -> object id -> (T_camera_object, tracking state, model version); -1 while initialising."""
        self.arrival: dict[int, float] = {}
        self.published_at: dict[int, float] = {}
        self.fields: dict[int, int] = {}
        self.clouds: dict[int, np.ndarray] = {}
        self.stats: dict[str, dict[str, Any]] = {}
        self.recorded: defaultdict[str, int] = defaultdict(int)
        self._subscribed: set[str] = set()
        for topic, (msgtype, qos) in OUTPUTS.items():
            self._record(topic, msgtype, qos)
        self.create_timer(1.0, self._discover_pose_topics)

    def _record(self, topic: str, msgtype: str, qos: str) -> None:
        sub = self.create_subscription(message_class(msgtype), topic, lambda raw, t=topic: self._on_raw(t, raw),
                                       latched_qos(32) if qos == "latched" else reliable_qos(100), raw=True)
        name = sub.topic_name
        self._subscribed.add(name)
        self.writer.add_topic(name, msgtype)
        self._names = getattr(self, "_names", {}) | {topic: name}

    def _discover_pose_topics(self) -> None:
        for name, types in self.get_topic_names_and_types():
            if name.endswith("/pose") and "/unpose/object_" in name and name not in self._subscribed:
                self._subscribed.add(name)
                self.writer.add_topic(name, types[0])
                self.create_subscription(message_class(types[0]), name, lambda raw, t=name: self._write(t, raw),
                                         reliable_qos(100), raw=True)

    def _write(self, name: str, raw: bytes) -> None:
        with self.lock:
            self.writer.write_raw(name, time.time_ns(), raw)
            self.recorded[name] += 1

    def _on_raw(self, topic: str, raw: bytes) -> None:
        self._write(self._names[topic], raw)
        now = time.monotonic()
        if topic == "unpose/objects":
            msg = deserialize_message(raw, ObjectArray)
            stamp = stamp_to_ns(msg.header.stamp)
            poses = {int(o.object_id): (matrix_from_pose(o.pose.pose), int(o.tracking_state), int(o.model_version))
                     for o in msg.objects
                     if o.tracking_state not in (ObjectState.TRACKING_UNINITIALIZED, ObjectState.TRACKING_INITIALIZING)}
            waiting = {int(o.object_id): -1 for o in msg.objects
                       if o.tracking_state == ObjectState.TRACKING_INITIALIZING}
            with self.lock:
                self.objects[stamp] = poses | waiting  # type: ignore[operator]
                self.arrival[stamp] = now
                self.lock.notify_all()
        elif topic == "unpose/gaussian_fields":
            msg = deserialize_message(raw, GaussianField)
            with self.lock:
                self.fields[int(msg.object_id)] = int(msg.version)
                self.lock.notify_all()
        elif topic == "unpose/completed_clouds":
            msg = deserialize_message(raw, PointCloud2)
            object_id = int(msg.header.frame_id.rsplit("_", 1)[-1])
            cloud = point_cloud2_to_arrays(msg)
            with self.lock:
                self.clouds[object_id] = np.stack([cloud["x"], cloud["y"], cloud["z"]], axis=1).astype(np.float64)
        elif topic.endswith("/stats"):
            with self.lock:
                self.stats[topic.split("/")[1]] = json.loads(deserialize_message(raw, String).data)
                self.lock.notify_all()

    def wait_for(self, predicate: Any, timeout_s: float) -> bool:  # noqa: ANN401
        """Wait until ``predicate()`` (called under the lock) is true."""
        deadline = time.monotonic() + timeout_s
        with self.lock:
            while not predicate():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self.lock.wait(min(left, 0.2))
        return True

    def tracking_has_model(self, object_id: int) -> bool:
        """Tracking reports a model for the object in its ~/stats (call under the lock)."""
        return str(object_id) in self.stats.get("unpose_tracking", {}).get("objects", {})

    def subscribers_ready(self, count: int) -> bool:
        """Every camera topic has ``count`` subscribers (each node picks raw or compressed as it arrives)."""
        return all(p.get_subscription_count() >= count for p in self.pubs.values())


def frame_groups(bag: BagReader, frame_topics: list[str]) -> list[tuple[int, int, list[Any]]]:
    """Group the bag's camera messages by header stamp: (stamp, log time, messages), in log order."""
    groups: dict[int, tuple[int, list[Any]]] = {}
    for message in bag.messages(frame_topics):
        stamp = stamp_to_ns(bag.deserialize(message).header.stamp)  # type: ignore[attr-defined]
        groups.setdefault(stamp, (message.log_time_ns, []))[1].append(message)
    return sorted(((s, t, m) for s, (t, m) in groups.items()), key=lambda g: g[1])


def ground_truth(bag: BagReader, writer: BagWriter) -> dict[int, dict[int, np.ndarray]]:
    """GT poses per stamp (also copied into the recording)."""
    out: dict[int, dict[int, np.ndarray]] = {}
    if topics.GROUND_TRUTH not in bag.topics:
        return out
    writer.add_topic(topics.GROUND_TRUTH, bag.topics[topics.GROUND_TRUTH][0])
    for message in bag.messages([topics.GROUND_TRUTH]):
        writer.write_raw(topics.GROUND_TRUTH, message.log_time_ns, message.rawdata)
        msg = bag.deserialize(message)
        out[stamp_to_ns(msg.header.stamp)] = {  # type: ignore[attr-defined]
            int(o.object_id): pose_to_matrix(o.pose.pose.position, o.pose.pose.orientation) for o in msg.objects}  # type: ignore[attr-defined]
    return out


def restamp_cdr(rawdata: bytes, offset_ns: int) -> bytes:
    """The message with ``header.stamp`` moved by ``offset_ns``.

    Every camera message type starts with a std_msgs/Header, whose stamp (int32 sec, uint32 nanosec)
    follows the 4-byte CDR encapsulation header, so the stamp is patched in place.
    """
    little = rawdata[1] == 1  # CDR_LE = 0x0001, CDR_BE = 0x0000
    fmt = "<iI" if little else ">iI"
    sec, nsec = struct.unpack_from(fmt, rawdata, 4)
    total = sec * 1_000_000_000 + nsec + offset_ns
    out = bytearray(rawdata)
    struct.pack_into(fmt, out, 4, total // 1_000_000_000, total % 1_000_000_000)
    return bytes(out)


def loop_shifts(groups: list[tuple[int, int, list[Any]]], loops: int) -> list[int]:
    """Stamp and log-time shift of each pass of :func:`looped` (the first is 0)."""
    if not groups:
        return [0]
    return bag_loop_shifts(groups[0][1], groups[-1][1], len(groups), loops)


def looped(groups: list[tuple[int, int, list[Any]]], loops: int) -> list[tuple[int, int, list[Any]]]:
    """``groups`` repeated ``loops`` times, each pass shifted in stamp and log time past the previous."""
    if loops <= 1 or not groups:
        return groups
    out = list(groups)
    for shift in loop_shifts(groups, loops)[1:]:
        out += [(stamp + shift, log + shift, [(m, shift) for m in msgs]) for stamp, log, msgs in groups]
    return out


def play(node: Replay, groups: list[tuple[int, int, list[Any]]], cfg: ReplayConfig) -> dict[str, int]:  # noqa: C901
    """Publish the frames; returns counts (published, frames without output, init waits that timed out)."""
    counts = {"published": 0, "no_output": 0, "init_timeouts": 0, "skipped": 0}
    waited: set[int] = set()
    start_wall, start_log = time.monotonic(), groups[0][1] if groups else 0
    for stamp, log_time, msgs in groups:
        if cfg.time_budget_s and time.monotonic() - start_wall > cfg.time_budget_s:
            counts["skipped"] += 1
            continue
        if cfg.rate > 0 and (delay := start_wall + (log_time - start_log) * 1e-9 / cfg.rate - time.monotonic()) > 0:
            time.sleep(delay)
        node.published_at[stamp] = time.monotonic()
        for message in msgs:
            if isinstance(message, tuple):  # a looped pass: restamp
                message, shift = message  # noqa: PLW2901
                node.pubs[message.topic].publish(restamp_cdr(message.rawdata, shift))
            else:
                node.pubs[message.topic].publish(message.rawdata)
        counts["published"] += 1
        if cfg.rate > 0:
            continue
        if not node.wait_for(lambda s=stamp: s in node.objects, cfg.frame_timeout_s):
            counts["no_output"] += 1
            continue
        with node.lock:
            new = [i for i, v in node.objects[stamp].items() if v == -1 and i not in waited]
        if not new:
            continue
        # A new object: once the prior has seen this frame, wait for its model to reach tracking.
        node.wait_for(lambda s=stamp: node.stats.get("unpose_prior", {}).get("last_stamp_ns", 0) >= s,
                      cfg.frame_timeout_s)
        for object_id in new:
            with node.lock:
                status = node.stats.get("unpose_prior", {}).get("objects", {}).get(str(object_id))
            if status != "initialized":
                continue
            waited.add(object_id)
            if not node.wait_for(lambda i=object_id: node.tracking_has_model(i), cfg.init_timeout_s):
                counts["init_timeouts"] += 1
    return counts


def launch_ros_args(cfg: ReplayConfig) -> tuple[str, ...]:
    """The graph's ROS arguments: in lockstep every frame waits for its answer, so no registration is deferred.

    Nor is a new object tracked against a provisional model: lockstep waits for its first real model (a
    provisional pose made the replay take that wait for done, and LM-O's sparse frames lost every object).
    """
    lockstep = ("-p", "registration:=inline", "-p", "provisional_tracking:=false") if cfg.rate <= 0 else ()
    return (*lockstep, *cfg.ros_args)  # the user's come last and win


def run_replay(cfg: ReplayConfig) -> dict[str, Any]:
    """Launch, play, record, score; returns the results (also written to ``<out>/results.json``)."""
    cfg.out.mkdir(parents=True, exist_ok=True)
    launcher = None
    if cfg.launch:
        launcher = Launcher(LaunchConfig(composed=cfg.composed, params_file=cfg.params_file,
                                         model_dir=str(cfg.out / "models"), namespace=cfg.namespace,
                                         ros_args=launch_ros_args(cfg), log_dir=cfg.out / "logs",
                                         background_nice=cfg.background_nice, executor=cfg.executor))
        launcher.start()
    context = Context()
    rclpy.init(context=context)
    t_start = time.monotonic()
    try:
        with BagReader(cfg.bag) as bag, BagWriter(cfg.out / "bag", cfg.storage) as writer:  # type: ignore[arg-type]
            gt = ground_truth(bag, writer)
            node = Replay(cfg, bag, writer, context)
            # The C++ events executor: the Python one's wait-set rebuild per recorded message took CPU from the graph.
            executor = EventsExecutor(context=context)
            executor.add_node(node)
            stop_spinning = threading.Event()
            spinner = threading.Thread(target=_spin, args=(executor, stop_spinning), daemon=True)
            spinner.start()
            groups = frame_groups(bag, node.frame_topics)
            groups = groups[: cfg.max_frames] if cfg.max_frames else groups
            gt |= {stamp + shift: poses for shift in loop_shifts(groups, cfg.loops)[1:] for stamp, poses in gt.items()}
            groups = looped(groups, cfg.loops)
            readers = 2 if cfg.launch else 1  # prior and tracking take camera frames
            if not node.wait_for(lambda: node.subscribers_ready(readers), 120.0):
                msg = f"the graph did not subscribe to {node.frame_topics} within 120 s (see {cfg.out / 'logs'})"
                raise UnposeError(msg)
            time.sleep(1.0)  # let every node's subscriptions match (sensor-data QoS keeps no history)
            t_play = time.monotonic()
            counts = play(node, groups, cfg)
            last = max(node.published_at, default=0)
            node.wait_for(lambda: last in node.objects, cfg.frame_timeout_s)
            time.sleep(2.5)  # the nodes' last ~/stats
            play_s = time.monotonic() - t_play
            stop_spinning.set()  # the events executor's shutdown waits for a spin() elsewhere to end
            spinner.join(5.0)
            executor.shutdown(timeout_sec=5)
            with node.lock:
                objects, clouds, stats = dict(node.objects), dict(node.clouds), dict(node.stats)
                published, arrival = dict(node.published_at), dict(node.arrival)
                recorded = dict(node.recorded)
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
        codes = launcher.stop() if launcher is not None else {}
    latency = [arrival[s] - published[s] for s in arrival if s in published]
    results: dict[str, Any] = {
        "bag": str(cfg.bag), "rate": cfg.rate, "frames": len(groups), **counts,
        "frames_with_output": len(objects), "play_seconds": play_s, "total_seconds": time.monotonic() - t_start,
        "end_to_end_latency_ms": {"p50": float(np.percentile(latency, 50) * 1e3),
                                  "p95": float(np.percentile(latency, 95) * 1e3)} if latency else {},
        "objects": score_objects(gt, objects, clouds, cfg.models, sorted(published)),
        "models": None if cfg.models is None else str(cfg.models),
        "nodes": stats, "exit_codes": codes, "recorded": recorded, "recording": str(cfg.out / "bag"),
    }
    (cfg.out / "results.json").write_text(json.dumps(results, indent=1, default=float))
    return results


def _spin(executor: Executor, stop: threading.Event) -> None:
    """Spin in short slices until ``stop`` or the context shuts down (an interrupted replay shuts it down)."""
    with contextlib.suppress(ExternalShutdownException):
        while not stop.is_set() and executor.context.ok():
            executor.spin_once(timeout_sec=0.1)


def _interrupt(signum: int, _frame: object) -> None:
    raise KeyboardInterrupt(signum)


def main(argv: Sequence[str] | None = None) -> int:
    """``unpose replay BAG [--rate R] [--out DIR] [--models DIR] [--composed] [-- ROS args]``."""
    args = list(sys.argv[1:] if argv is None else argv)
    ros_args = args[args.index("--") + 1:] if "--" in args else []
    own = args[: args.index("--")] if "--" in args else args
    p = argparse.ArgumentParser(prog="unpose replay", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("bag", type=Path)
    p.add_argument("--rate", type=float, default=1.0, help="speed factor; 0 = as fast as the graph keeps up")
    p.add_argument("--out", type=Path, default=None, help="output folder (default: a new temporary one)")
    p.add_argument("--models", type=Path, default=None, help="BOP models folder for ADD/ADD-S")
    p.add_argument("--composed", action="store_true", help="run the graph in one process")
    p.add_argument("--no-launch", action="store_true", help="use an already running graph")
    p.add_argument("--params", type=Path, default=DEFAULT_PARAMS)
    p.add_argument("--max-frames", type=int, default=0)
    p.add_argument("--loops", type=int, default=1, help="play the frames this many times (restamped), for load tests")
    p.add_argument("--storage", choices=["mcap", "sqlite3"], default="mcap")
    p.add_argument("--json", action="store_true", help="print results.json instead of the tables")
    p.add_argument("--background-nice", type=int, default=10,
                   help="niceness of prior, mapping and backend (as unpose launch; 0 = as tracking)")
    p.add_argument("--executor", choices=EXECUTORS, default="events",
                   help="the nodes' rclpy executor (as unpose launch)")
    a = p.parse_args(own)
    out = a.out or Path(tempfile.mkdtemp(prefix="unpose_replay_"))
    signal.signal(signal.SIGTERM, _interrupt)  # as Ctrl-C: the launched graph is stopped, not orphaned
    cfg = ReplayConfig(a.bag, out, a.rate, a.models, not a.no_launch, a.composed, a.params, max_frames=a.max_frames,
                       loops=a.loops, storage=a.storage, ros_args=tuple(ros_args), background_nice=a.background_nice,
                       executor=a.executor)
    try:
        results = run_replay(cfg)
    except (UnposeError, OSError) as err:
        print(f"unpose replay: {err}", file=sys.stderr)  # noqa: T201
        return 2
    except KeyboardInterrupt:
        return 130
    print(json.dumps(results, indent=1, default=float) if a.json else report(results))  # noqa: T201
    print(f"\nrecording, models, logs and results.json in {out}")  # noqa: T201
    if results.get("frames", 0) and not results.get("frames_with_output", 0):
        # Nothing came back (a graph that drops every frame, e.g. stamps behind a running graph's): a failure,
        # not a table of NaN with exit 0.
        print(f"unpose replay: no output for any of the {results['frames']} frames played", file=sys.stderr)  # noqa: T201
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
