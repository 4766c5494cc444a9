"""Checks of camera input at the node edge: implausible intrinsics, oversized images, stamps going back."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import pytest
from rclpy.parameter import Parameter

from unpose_core.interfaces import CameraIntrinsics
from unpose_core.io.camera_check import CameraInfoError, check_intrinsics
from unpose_core.io.errors import ImageError
from unpose_ros import conversions as cv
from unpose_ros.nodes.base import UnposeNode
from unpose_ros.nodes.frames import FrameInput, decode_frame, image_size

if TYPE_CHECKING:

    from rclpy.context import Context

    from unpose_core.io.sync import SyncGroup

INTR = CameraIntrinsics(16, 12, 20.0, 20.0, 7.5, 5.5)
SEC = 1_000_000_000


@pytest.mark.parametrize(("fx", "fy", "cx", "cy", "size", "why"), [
    (1e-9, 1e-9, 320.0, 240.0, (640, 480), "focal length outside"),
    (float("nan"), 600.0, 320.0, 240.0, (640, 480), "fx not finite"),
    (600.0, float("inf"), 320.0, 240.0, (640, 480), "fy not finite"),
    (2e5, 2e5, 320.0, 240.0, (640, 480), "focal length outside"),
    (600.0, 600.0, float("nan"), 240.0, (640, 480), "cx not finite"),
    (600.0, 600.0, 1e9, 240.0, (640, 480), "principal point"),
    (600.0, 600.0, 320.0, 240.0, (0, 480), "size 0x480"),
])
def test_camera_info_with_implausible_intrinsics_is_a_camera_info_error(
        fx: float, fy: float, cx: float, cy: float, size: tuple[int, int], why: str) -> None:
    msg = cv.camera_info_from_intrinsics(CameraIntrinsics(640, 480, 600.0, 600.0, 320.0, 240.0))
    msg.k = [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]
    msg.width, msg.height = size
    with pytest.raises(CameraInfoError, match=f"no valid intrinsics: {why}"):
        cv.intrinsics_from_camera_info(msg)


def test_cropped_keyframe_intrinsics_with_principal_point_outside_the_crop_are_accepted() -> None:
    intr = CameraIntrinsics(40, 30, 615.0, 615.0, -280.5, 219.5)  # a crop at (600, 20) of a 640x480 image
    assert check_intrinsics(intr) is intr


def test_image_size_is_read_from_headers_without_decoding() -> None:
    rgb = np.zeros((12, 16, 3), np.uint8)
    depth = np.full((12, 16), 0.5, np.float32)
    assert image_size(cv.image_msg(rgb, "rgb8")) == (16, 12)
    assert image_size(cv.compressed_image_msg(rgb, "rgb8", "png")) == (16, 12)
    assert image_size(cv.compressed_image_msg(rgb, "rgb8", "jpeg")) == (16, 12)
    assert image_size(cv.compressed_depth_msg(depth, "32FC1")) == (16, 12)


def _parts(stamp: int, *, info: Any = None, color: Any = None) -> dict[str, Any]:
    labels = np.zeros((12, 16), np.uint16)
    labels[3:8, 4:10] = 5
    parts = {"color": color or cv.image_msg(np.full((12, 16, 3), 90, np.uint8), "rgb8", stamp, "cam"),
             "depth": cv.image_msg(np.full((12, 16), 0.6, np.float32), "32FC1", stamp, "cam"),
             "camera_info": info or cv.camera_info_from_intrinsics(INTR, stamp, "cam"),
             "mask": cv.image_msg(labels, "mono16", stamp, "cam")}
    for msg in parts.values():
        msg.header.stamp = cv.time_msg(stamp)
    return parts


def _feed(inputs: FrameInput, parts: dict[str, Any]) -> None:
    for stream, msg in parts.items():
        inputs._on_message(stream, "raw", msg)  # noqa: SLF001


def test_bad_camera_info_is_counted_at_arrival_and_its_frame_fails_to_decode(context: Context) -> None:
    node = UnposeNode("test_bad_info", context=context)
    groups: list[SyncGroup[Any]] = []
    inputs = FrameInput(node, groups.append)
    bad = cv.camera_info_from_intrinsics(INTR)
    bad.k = [1e-9, 0.0, 7.5, 0.0, 1e-9, 5.5, 0.0, 0.0, 1.0]
    _feed(inputs, _parts(SEC, info=bad))
    _feed(inputs, _parts(2 * SEC))
    assert node.stats.get("frames.bad_camera_info") == 1
    assert len(groups) == 2
    with pytest.raises(ImageError, match="focal length outside"):
        decode_frame(groups[0])
    assert decode_frame(groups[1]).intrinsics == INTR
    node.destroy_node()


@pytest.mark.parametrize("variant", ["raw", "compressed"])
def test_oversized_image_is_dropped_before_decoding_and_counted(context: Context, variant: str) -> None:
    node = UnposeNode(f"test_too_large_{variant}", context=context,
                      parameter_overrides=[Parameter("inputs.max_pixels", value=16 * 12)])
    groups: list[SyncGroup[Any]] = []
    inputs = FrameInput(node, groups.append)

    def colour(rows: int, stamp: int) -> Any:
        pixels = np.full((rows, 16, 3), 90, np.uint8)
        msg = cv.image_msg(pixels, "rgb8") if variant == "raw" else cv.compressed_image_msg(pixels, "rgb8", "png")
        msg.header.stamp = cv.time_msg(stamp)
        return msg

    for k, rows in enumerate((13, 12), start=1):
        parts = _parts(k * SEC)
        inputs._on_message("color", variant, colour(rows, k * SEC))  # noqa: SLF001
        _feed(inputs, {s: m for s, m in parts.items() if s != "color"})
    assert node.stats.get("frames.too_large") == 1
    assert [g.stamp_ns for g in groups] == [2 * SEC]
    assert inputs.counters()["inputs.received.color"] == 1
    node.destroy_node()


def test_stamps_going_back_restart_the_synchronizer_and_call_the_hook(context: Context) -> None:
    node = UnposeNode("test_time_reset", context=context)
    groups: list[SyncGroup[Any]] = []
    resets: list[int] = []
    inputs = FrameInput(node, groups.append, on_time_reset=lambda: resets.append(len(groups)))
    for t in (100, 101, 102):
        _feed(inputs, _parts(t * SEC))
    for t in (1, 2):  # the bag starts again
        _feed(inputs, _parts(t * SEC))
    assert [g.stamp_ns // SEC for g in groups] == [100, 101, 102, 1, 2]
    assert resets == [3]  # called once, before the first group of the new timeline
    counters = node.snapshot()["counters"]
    assert counters["sync.time_reset"] == 1
    assert counters.get("sync.dropped.color.out_of_order", 0) == 0
    node.destroy_node()


def test_negative_limits_are_refused(context: Context) -> None:
    node = UnposeNode("test_bad_limits", context=context,
                      parameter_overrides=[Parameter("inputs.max_pixels", value=0)])
    with pytest.raises(ValueError, match=r"inputs\.max_pixels must be >= 1"):
        FrameInput(node, lambda _g: None)
    node.destroy_node()


def test_samples_the_middleware_lost_are_counted_per_stream(context: Context) -> None:
    from types import SimpleNamespace  # noqa: PLC0415

    node = UnposeNode("test_lost_samples", context=context)
    inputs = FrameInput(node, lambda _g: None)
    # Every camera subscription carries the message-lost handler (what DDS reports for lost fragments).
    for subs in inputs._subs.values():  # noqa: SLF001
        for sub in subs.values():
            assert sub.event_handlers, sub.topic_name
    inputs.on_lost("color", SimpleNamespace(total_count=3, total_count_change=3))
    inputs.on_lost("color", SimpleNamespace(total_count=3, total_count_change=0))
    inputs.on_lost("depth", SimpleNamespace(total_count=1, total_count_change=1))
    assert node.stats.get("inputs.lost.color") == 3
    assert node.stats.get("inputs.lost.depth") == 1
    node.destroy_node()
