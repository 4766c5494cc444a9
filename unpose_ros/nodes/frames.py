"""Camera inputs of a node: colour, depth, camera_info and instance labels, synchronized by stamp.

Callbacks only read stamps and push messages into ``unpose_core.io.sync.StampSynchronizer`` (drops
are counted by stream and reason); complete groups go to the node's worker, which decodes them
with :func:`decode_frame`. Image streams accept raw ``sensor_msgs/Image`` and image_transport's
``compressed`` / ``compressedDepth`` variants: with ``inputs.transport: auto`` both are subscribed
and the one that delivers first is used (the other is ignored and counted).

Checks at arrival, before anything is queued or decoded (each counted on the node's ``~/stats``):
- ``frames.too_large``: an image of more than ``inputs.max_pixels`` pixels (raw: its header; compressed:
  the PNG/JPEG header, or more bytes than an uncompressed RGB image of that size) is dropped, so one
  4000x4000 frame cannot cost gigabytes and minutes.
- ``frames.bad_camera_info``: a camera_info whose intrinsics fail ``check_intrinsics`` (NaN, inf, a
  1e-9 px focal length). It is still queued, so its frame forms and :func:`decode_frame` rejects it
  with a ``CameraInfoError`` (an ``ImageError``, counted ``frames.bad`` by the node).
- ``sync.time_reset``: the stamps went back on every stream by more than ``inputs.time_reset_s``; the
  synchronizer restarted and ``on_time_reset`` is called (trackers reset their motion models).
"""

from __future__ import annotations

import struct
import threading
from typing import TYPE_CHECKING, Any

from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.event_handler import SubscriptionEventCallbacks
from sensor_msgs.msg import CameraInfo, CompressedImage, Image

from unpose_core.interfaces import RgbdFrame
from unpose_core.io import topics
from unpose_core.io.camera_check import check_intrinsics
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
DEFAULT_MAX_PIXELS = 1920 * 1200
"""Largest image accepted by default (a RealSense D4xx colour stream is at most 1920x1080)."""


class FrameInput:
    """Subscriptions + synchronizer; calls ``on_group`` (from the callback thread) per complete group."""

    def __init__(self, node: UnposeNode, on_group: Callable[[SyncGroup[Any]], None],
                 on_time_reset: Callable[[], None] | None = None) -> None:
        """Declare the ``inputs.*`` parameters and subscribe.

        ``on_time_reset`` (also settable later as the attribute) is called from the callback thread
        after the stamps jumped back and the synchronizer restarted: motion models must restart too.
        """
        self.node = node
        self.on_group = on_group
        self.on_time_reset = on_time_reset
        defaults = topics.FrameTopics()
        names = {s: node.param(f"inputs.{s}", getattr(defaults, s), f"{s} topic (remappable)") for s in STREAMS}
        transport = node.param("inputs.transport", "auto", "image streams: auto | raw | compressed")
        if transport not in TRANSPORTS:
            msg = f"inputs.transport must be one of {TRANSPORTS}, got {transport!r}"
            raise ValueError(msg)
        tolerance_ms = node.param("inputs.sync_tolerance_ms", 5.0, "max stamp difference within a frame, ms")
        max_queue = node.param("inputs.sync_queue", 30, "messages kept per stream while waiting for partners")
        reset_s = node.param("inputs.time_reset_s", 2.0, "stamps this far back on every stream restart the "
                             "synchronizer (bag loop, sim-time reset); 0 = never")
        self.max_pixels = int(node.param("inputs.max_pixels", DEFAULT_MAX_PIXELS,
                                         "larger images are dropped before decoding (frames.too_large)"))
        if self.max_pixels < 1 or reset_s < 0:
            msg = f"inputs.max_pixels must be >= 1 and inputs.time_reset_s >= 0, got {self.max_pixels}, {reset_s}"
            raise ValueError(msg)
        qos = reliable_qos(5) if node.param("inputs.reliable", False, "reliable instead of sensor-data QoS") \
            else SENSOR_QOS
        self.sync: StampSynchronizer[Any] = StampSynchronizer(STREAMS, round(tolerance_ms * 1e6), max_queue,
                                                              round(reset_s * 1e9) or None)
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
            # DDS tells a best-effort reader when it gave up on samples (a raw 640x480 image lost a fragment):
            # counted per stream, so fragment loss is visible in ~/stats and not only as unmatched groups.
            events = SubscriptionEventCallbacks(message_lost=lambda info, s=stream: self.on_lost(s, info))
            self._subs[stream] = {
                v: node.create_subscription(typ, topic, lambda m, s=stream, v=v: self._on_message(s, v, m), qos,
                                            callback_group=group, event_callbacks=events)
                for v, (typ, topic) in variants.items()}
        self.topics = {s: [sub.topic_name for sub in subs.values()] for s, subs in self._subs.items()}
        node.stats.extra["sync"] = self.counters
        node.get_logger().info(f"inputs: {self.topics}, tolerance {tolerance_ms} ms")

    def on_lost(self, stream: str, info: Any) -> None:  # noqa: ANN401 - rmw_message_lost_status_t
        """Count the samples the middleware lost on ``stream`` (``inputs.lost.<stream>``)."""
        lost = int(getattr(info, "total_count_change", 0))
        if lost > 0:
            self.node.stats.inc(f"inputs.lost.{stream}", lost)

    def _on_message(self, stream: str, variant: str, msg: Any) -> None:  # noqa: ANN401
        chosen = self._chosen.setdefault(stream, variant)
        if chosen != variant:  # auto transport: the variant that delivered first wins, the other is ignored
            self.node.stats.inc(f"inputs.ignored.{stream}.{variant}")
            return
        if self.received[stream] == 0 and len(self._subs[stream]) > 1:
            self.node.get_logger().info(f"{stream}: using {variant} transport")
        stamp = stamp_to_ns(msg.header.stamp)
        if not self._acceptable(stream, msg, stamp):
            return
        with self._lock:
            self.received[stream] += 1
            before, resets = self.sync.stats.total_dropped, self.sync.stats.time_resets
            groups = self.sync.push(stream, stamp, msg)
            reset = self.sync.stats.time_resets > resets
            if self.sync.stats.total_dropped > before:
                self.node.warn_throttled("sync", f"input sync: {self.sync.stats.summary()}")
        if reset:
            self.node.get_logger().warning(f"input stamps went back in time (now {stamp} ns): synchronizer "
                                           "restarted (bag loop, sim-time reset or a new publisher)")
            if self.on_time_reset is not None:
                self.on_time_reset()
        for group in groups:
            self.on_group(group)
        self._warn_if_stream_missing()

    def _acceptable(self, stream: str, msg: Any, stamp: int) -> bool:  # noqa: ANN401
        """Arrival checks (see the module docstring): False = dropped here, counted."""
        if stream == "camera_info":
            try:
                check_intrinsics(intrinsics_from_camera_info(msg))
            except ImageError as err:
                self.node.stats.inc("frames.bad_camera_info")
                self.node.warn_throttled("camera_info", f"camera_info at {stamp} ns: {err}")
            return True  # queued all the same: its frame is then rejected (and counted) as a bad frame
        size = image_size(msg)
        too_large = size[0] * size[1] > self.max_pixels if size is not None \
            else hasattr(msg, "format") and len(msg.data) > 3 * self.max_pixels
        if too_large:
            self.node.stats.inc("frames.too_large")
            shown = f"{size[0]}x{size[1]} px" if size else f"{len(msg.data)} bytes"
            self.node.warn_throttled("too_large", f"{stream} at {stamp} ns is {shown}, more than "
                                                  f"inputs.max_pixels = {self.max_pixels}; dropped")
            return False
        return True

    def _warn_if_stream_missing(self) -> None:
        silent = [s for s, n in self.received.items() if n == 0]
        if silent and max(self.received.values()) >= 10:
            self.node.warn_throttled("silent", f"no messages on {[self.topics[s] for s in silent]}; frames "
                                               "cannot be synchronized", 10.0)

    def counters(self) -> dict[str, int]:
        """Received messages per stream and synchronizer drops, flat for ``~/stats``."""
        with self._lock:
            out = {f"inputs.received.{s}": n for s, n in self.received.items()}
            out["sync.groups"] = self.sync.stats.groups
            out["sync.time_reset"] = self.sync.stats.time_resets
            out.update({f"sync.dropped.{s}.{r}": n for (s, r), n in self.sync.stats.dropped.items()})
        return out


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
"""JPEG start-of-frame markers (C4 = Huffman tables, C8 reserved, CC = arithmetic conditioning)."""


def image_size(msg: Any) -> tuple[int, int] | None:  # noqa: ANN401
    """(width, height) of an image message without decoding its pixels; None when unknown.

    Raw: the header fields. Compressed: the PNG IHDR chunk (also behind compressedDepth's 12-byte
    header) or the first JPEG start-of-frame segment.
    """
    if not hasattr(msg, "format"):
        return int(msg.width), int(msg.height)
    data = bytes(msg.data[:65536])  # a JPEG's frame header follows its tables, well within 64 KiB
    at = data.find(_PNG_SIGNATURE, 0, 64)
    if at >= 0 and len(data) >= at + 24:
        width, height = struct.unpack(">II", data[at + 16: at + 24])
        return int(width), int(height)
    if data[:2] != b"\xff\xd8":
        return None
    i = 2
    while i + 9 <= len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker in _JPEG_SOF:
            height, width = struct.unpack(">HH", data[i + 5: i + 9])
            return int(width), int(height)
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        i += 2 + struct.unpack(">H", data[i + 2: i + 4])[0]
    return None


def decode_frame(group: SyncGroup[Any]) -> RgbdFrame:
    """Decode one synchronized group; ImageError on bad encodings, sizes or intrinsics.

    Implausible intrinsics raise ``CameraInfoError``, a subclass of ImageError (see
    ``unpose_core.io.camera_check.check_intrinsics``).
    """
    items = group.items
    rgb = rgb_from_msg(items["color"])
    depth = depth_from_msg(items["depth"])
    labels = labels_from_msg(items["mask"])
    intrinsics = check_intrinsics(intrinsics_from_camera_info(items["camera_info"]))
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
        node.warn_throttled("no_depth", f"frame at {frame.stamp_ns} ns has no valid depth (all 0/NaN)")
    if frame.labels is None or not frame.labels.any():
        node.stats.inc("frames.empty_mask")
