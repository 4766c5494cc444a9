"""segmenter_node: the built-in tabletop segmenter, depth in, instance labels out.

In: aligned depth (``inputs.depth``, 16UC1 mm or 32FC1 m; raw, or image_transport's compressedDepth with
``inputs.transport: compressed``) and ``inputs.camera_info`` (sensor-data QoS, or reliable with
``inputs.reliable``). The latest camera_info is used for each depth image (intrinsics do not change
while a driver runs). Out: mono16 instance labels on ``segmenter.output`` (default
``/camera/camera/instance_labels``, the topic the other nodes read) with the depth image's stamp and
frame_id, 0 = background, value = an id kept stable over time. It hosts
:class:`unpose_core.segmentation.TabletopSegmenter`; its parameters are ``segmenter.*`` (the fields of
:class:`~unpose_core.segmentation.SegmenterConfig`).

``~/stats`` counts ``frames.segmented``, ``frames.no_plane``, ``frames.bad``, ``frames.no_camera_info``,
``objects.entered`` and ``objects.left``, times ``segment`` (and its steps ``segment.plane``,
``segment.cluster``, ``segment.ids``), and lists the live ids.
"""

from __future__ import annotations

import sys
import threading
from typing import TYPE_CHECKING, Any

from sensor_msgs.msg import CameraInfo, CompressedImage, Image

from unpose_core.io import topics
from unpose_core.io.errors import ImageError
from unpose_core.io.messages import depth_from_msg, intrinsics_from_camera_info, stamp_to_ns
from unpose_core.segmentation import SegmentationError, SegmenterConfig, TabletopSegmenter
from unpose_ros import conversions as cv
from unpose_ros.nodes.base import SENSOR_QOS, UnposeNode, reliable_qos

if TYPE_CHECKING:
    from collections.abc import Sequence

    from unpose_core.interfaces import CameraIntrinsics

TIME_RESET_NS = 2_000_000_000
"""Depth stamps this far back mean a new time line (bag loop): ids and the plane start again."""


class SegmenterNode(UnposeNode):
    """Segments every depth frame it can keep up with (a latest-only worker) and publishes the labels."""

    def __init__(self, **kwargs: Any) -> None:  # noqa: ANN401
        """Declare parameters, build the segmenter, subscribe and advertise."""
        super().__init__("unpose_segmenter", **kwargs)
        self.config = self.declare_config("segmenter", SegmenterConfig())
        self.segmenter = TabletopSegmenter(self.config)
        depth_topic = self.param("inputs.depth", topics.DEPTH, "depth topic (remappable)")
        info_topic = self.param("inputs.camera_info", topics.CAMERA_INFO, "camera_info topic (remappable)")
        transport = self.param("inputs.transport", "auto", "depth stream: auto/raw = raw Image, compressed = "
                               "image_transport's compressedDepth")
        qos = reliable_qos(5) if self.param("inputs.reliable", False, "reliable inputs instead of sensor-data "
                                            "QoS") else SENSOR_QOS
        output = self.param("segmenter.output", topics.MASK, "instance-label topic (mono16)")
        self.labels_pub = self.create_publisher(Image, output, reliable_qos(5))
        self._lock = threading.Lock()
        self._intrinsics: CameraIntrinsics | None = None
        self._last_stamp_ns = 0
        self.worker = self.make_worker("segment", self._handle, capacity=1)
        self.create_subscription(CameraInfo, info_topic, self._on_info, qos)
        if transport == "compressed":
            self.create_subscription(CompressedImage, depth_topic + topics.COMPRESSED_DEPTH_SUFFIX,
                                     self.worker.submit, qos)
        else:
            self.create_subscription(Image, depth_topic, self.worker.submit, qos)
        self.get_logger().info(f"segmenting {depth_topic} ({transport}) with {info_topic} into {output}")

    def _on_info(self, msg: CameraInfo) -> None:
        try:
            intrinsics = intrinsics_from_camera_info(msg)
        except ImageError as err:
            self.stats.inc("frames.bad_camera_info")
            self.warn_throttled("camera_info", f"camera_info: {err}")
            return
        with self._lock:
            self._intrinsics = intrinsics

    def _handle(self, msgs: list[Any]) -> None:
        msg = msgs[0]
        stamp = stamp_to_ns(msg.header.stamp)
        with self._lock:
            intrinsics = self._intrinsics
        if intrinsics is None:
            self.stats.inc("frames.no_camera_info")
            self.warn_throttled("no_camera_info", "no camera_info yet; depth frames are skipped")
            return
        if stamp + TIME_RESET_NS < self._last_stamp_ns:
            self.segmenter.reset()
            self.stats.inc("sync.time_reset")
        self._last_stamp_ns = stamp
        try:
            depth = depth_from_msg(msg)
            result = self.segmenter.segment(depth, intrinsics)
        except (ImageError, SegmentationError, ValueError) as err:
            self.stats.inc("frames.bad")
            self.warn_throttled("bad_depth", f"bad depth frame at {stamp} ns: {err}")
            return
        self.publish(self.labels_pub, cv.image_msg(result.labels, "mono16", stamp, msg.header.frame_id))
        self.stats.inc("frames.segmented")
        if result.plane is None:
            self.stats.inc("frames.no_plane")
        self.stats.inc("objects.entered", len(result.entered))
        self.stats.inc("objects.left", len(result.left))
        for step, ms in result.timings_ms.items():
            if step != "total":
                self.stats.timing(f"segment.{step}", ms / 1e3)
        if result.entered or result.left:
            self.get_logger().info(f"objects entered {list(result.entered)}, left {list(result.left)}; "
                                   f"now {result.object_ids}")

    def snapshot(self) -> dict[str, Any]:
        """Stats plus the live ids and the newest depth stamp handled."""
        snap = super().snapshot()
        snap["last_stamp_ns"] = self._last_stamp_ns
        snap["objects"] = self.segmenter.ids.live_ids
        return snap


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m unpose_ros.nodes.segmenter_node [--ros-args ...]``."""
    from unpose_ros.nodes.runner import run  # noqa: PLC0415

    return run(["segmenter"], argv)


if __name__ == "__main__":
    sys.exit(main())
