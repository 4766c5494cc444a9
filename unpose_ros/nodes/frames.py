"""Camera inputs of a node: colour, depth, camera_info and instance labels, synchronized by stamp.

Callbacks only read stamps and push messages into ``unpose_core.io.sync.StampSynchronizer`` (drops
are counted by stream and reason); complete groups go to the node's worker, which decodes them
with :func:`decode_frame`. Image streams accept raw ``sensor_msgs/Image`` and image_transport's
``compressed`` / ``compressedDepth`` variants: with ``inputs.transport: auto`` both are subscribed
and the one that delivers first is used (the other is ignored and counted).
"""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING, Any

from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from sensor_msgs.msg import CameraInfo, CompressedImage, Image

from unpose_core.interfaces import RgbdFrame
from unpose_core.io import topics
from unpose_core.io.errors import ImageError
from unpose_core.io.messages import (
    depth_from_msg,
    intrinsics_from_camera_info,
    labels_from_msg,
    rgb_from_msg,
    stamp_to_ns,
)
from unpose_core.io.sync import StampSynchronizer, SyncGroup
from unpose_ros.nodes.base import SENSOR_QOS, reliable_qos

if TYPE_CHECKING:
    from collections.abc import Callable

    from rclpy.subscription import Subscription

    from unpose_ros.nodes.base import UnposeNode

STREAMS = ("color", "depth", "camera_info", "mask")
_SUFFIX = {"color": topics.COMPRESSED_SUFFIX, "depth": topics.COMPRESSED_DEPTH_SUFFIX,
           "mask": topics.COMPRESSED_SUFFIX}
TRANSPORTS = ("auto", "raw", "compressed")


class FrameInput:
    """Subscriptions + synchronizer; calls ``on_group`` (from the callback thread) per complete group."""

    def __init__(self, node: UnposeNode, on_group: Callable[[SyncGroup[Any]], None]) -> None:
        """Declare the ``inputs.*`` parameters and subscribe."""
        self.node = node
        self.on_group = on_group
        defaults = topics.FrameTopics()
        names = {s: node.param(f"inputs.{s}", getattr(defaults, s), f"{s} topic (remappable)") for s in STREAMS}
        transport = node.param("inputs.transport", "auto", "image streams: auto | raw | compressed")
        if transport not in TRANSPORTS:
            msg = f"inputs.transport must be one of {TRANSPORTS}, got {transport!r}"
            raise ValueError(msg)
        tolerance_ms = node.param("inputs.sync_tolerance_ms", 5.0, "max stamp difference within a frame, ms")
        max_queue = node.param("inputs.sync_queue", 30, "messages kept per stream while waiting for partners")
        qos = reliable_qos(5) if node.param("inputs.reliable", False, "reliable instead of sensor-data QoS") \
            else SENSOR_QOS
        self.sync: StampSynchronizer[Any] = StampSynchronizer(STREAMS, round(tolerance_ms * 1e6), max_queue)
        self._lock = threading.Lock()
        self.received = dict.fromkeys(STREAMS, 0)
        # Not destroyed once chosen: destroying a subscription while a multi-threaded executor builds its
        # wait set crashes rclpy (InvalidHandle); set inputs.transport to raw or compressed to subscribe one.
        self._chosen: dict[str, str] = {}
        # One exclusive group: the synchronizer sees one message at a time even under a multi-threaded executor.
        group = MutuallyExclusiveCallbackGroup()
        self._subs: dict[str, dict[str, Subscription]] = {}
        for stream, name in names.items():
            variants: dict[str, tuple[type, str]] = {}
            if stream == "camera_info":
                variants["raw"] = (CameraInfo, name)
            else:
                if transport in ("auto", "raw"):
                    variants["raw"] = (Image, name)
                if transport in ("auto", "compressed"):
                    variants["compressed"] = (CompressedImage, name + _SUFFIX[stream])
            self._subs[stream] = {
                v: node.create_subscription(typ, topic, lambda m, s=stream, v=v: self._on_message(s, v, m), qos,
                                            callback_group=group)
                for v, (typ, topic) in variants.items()}
        self.topics = {s: [sub.topic_name for sub in subs.values()] for s, subs in self._subs.items()}
        node.stats.extra["sync"] = self.counters
        node.get_logger().info(f"inputs: {self.topics}, tolerance {tolerance_ms} ms")

    def _on_message(self, stream: str, variant: str, msg: Any) -> None:  # noqa: ANN401
        chosen = self._chosen.setdefault(stream, variant)
        if chosen != variant:  # auto transport: the variant that delivered first wins, the other is ignored
            self.node.stats.inc(f"inputs.ignored.{stream}.{variant}")
            return
        if self.received[stream] == 0 and len(self._subs[stream]) > 1:
            self.node.get_logger().info(f"{stream}: using {variant} transport")
        stamp = stamp_to_ns(msg.header.stamp)
        with self._lock:
            self.received[stream] += 1
            before = self.sync.stats.total_dropped
            groups = self.sync.push(stream, stamp, msg)
            if self.sync.stats.total_dropped > before:
                self.node.get_logger().warning(f"input sync: {self.sync.stats.summary()}", throttle_duration_sec=5.0)
        for group in groups:
            self.on_group(group)
        self._warn_if_stream_missing()

    def _warn_if_stream_missing(self) -> None:
        silent = [s for s, n in self.received.items() if n == 0]
        if silent and max(self.received.values()) >= 10:
            self.node.get_logger().warning(f"no messages on {[self.topics[s] for s in silent]}; frames cannot "
                                           "be synchronized", throttle_duration_sec=10.0)

    def counters(self) -> dict[str, int]:
        """Received messages per stream and synchronizer drops, flat for ``~/stats``."""
        with self._lock:
            out = {f"inputs.received.{s}": n for s, n in self.received.items()}
            out["sync.groups"] = self.sync.stats.groups
            out.update({f"sync.dropped.{s}.{r}": n for (s, r), n in self.sync.stats.dropped.items()})
        return out


def decode_frame(group: SyncGroup[Any]) -> RgbdFrame:
    """Decode one synchronized group; ImageError on bad encodings, sizes or intrinsics."""
    items = group.items
    rgb = rgb_from_msg(items["color"])
    depth = depth_from_msg(items["depth"])
    labels = labels_from_msg(items["mask"])
    intrinsics = intrinsics_from_camera_info(items["camera_info"])
    h, w = rgb.shape[:2]
    for name, shape in (("depth", depth.shape[:2]), ("mask", labels.shape[:2]),
                        ("camera_info", (intrinsics.height, intrinsics.width))):
        if shape != (h, w):
            msg = f"{name} is {shape[1]}x{shape[0]} but colour is {w}x{h}"
            raise ImageError(msg)
    frame_id = items["color"].header.frame_id or topics.CAMERA_FRAME
    return RgbdFrame(group.stamp_ns, frame_id, rgb, depth, intrinsics, labels)


def count_frame_problems(node: UnposeNode, frame: RgbdFrame) -> None:
    """Count (and log, throttled) frames that decode but cannot help: no depth at all, no labelled object."""
    if not (frame.depth > 0).any():
        node.stats.inc("frames.no_depth")
        node.get_logger().warning(f"frame at {frame.stamp_ns} ns has no valid depth (all 0/NaN)",
                                  throttle_duration_sec=5.0)
    if frame.labels is None or not frame.labels.any():
        node.stats.inc("frames.empty_mask")
