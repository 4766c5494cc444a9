"""Node infrastructure without other processes: workers, parameters, message conversions, model store."""

from __future__ import annotations

import threading
import time
from typing import TYPE_CHECKING

import numpy as np
import pytest
import rclpy
import yaml
from conftest import ROOT
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from unpose_msgs.msg import GaussianField as GaussianFieldMsg

from unpose_core.gaussians.field import GaussianArrays, GaussianField
from unpose_core.gaussians.keyframe import Keyframe
from unpose_core.interfaces import CameraIntrinsics
from unpose_core.io.errors import ImageError
from unpose_core.session import SessionConfig
from unpose_ros import conversions as cv
from unpose_ros.nodes import messages
from unpose_ros.nodes.base import KeyedLatch, UnposeNode, latched_qos
from unpose_ros.nodes.model_store import ModelMeta, ModelStore
from unpose_ros.nodes.runner import NODES, node_class

if TYPE_CHECKING:
    from pathlib import Path

    from rclpy.context import Context


def test_latest_only_worker_drops_the_oldest_pending_item_and_counts_it(context: Context) -> None:
    node = UnposeNode("test_worker", context=context)
    gate, handled = threading.Event(), []

    def slow(items: list[int]) -> None:
        gate.wait(5)
        handled.extend(items)

    worker = node.make_worker("w", slow, capacity=1)
    assert worker.submit(1)          # taken by the thread, which now blocks
    time.sleep(0.2)
    assert worker.submit(2)          # waits in the slot
    assert not worker.submit(3)      # replaces 2
    gate.set()
    deadline = time.monotonic() + 5
    while not worker.idle and time.monotonic() < deadline:
        time.sleep(0.01)
    assert handled == [1, 3]
    assert node.stats.get("w.dropped") == 1 and node.stats.get("w.submitted") == 3
    node.destroy_node()


def test_worker_drops_only_droppable_items_and_keeps_an_objects_state(context: Context) -> None:
    """A flood of candidates must not push an object's initialisation out of a full queue."""
    node = UnposeNode("test_worker_droppable", context=context)
    gate, handled = threading.Event(), []

    def slow(items: list[tuple[str, int]]) -> None:
        gate.wait(5)
        handled.extend(items)

    worker = node.make_worker("w", slow, capacity=2, batch=True, droppable=lambda e: e[0] == "candidate")
    worker.submit(("candidate", 0))  # taken by the thread, which now blocks
    time.sleep(0.2)
    assert worker.submit(("views", 1))
    assert worker.submit(("candidate", 2))
    assert not worker.submit(("candidate", 3))   # full: the oldest candidate (2) goes, not the views
    assert not worker.submit(("first", 4))       # full: candidate 3 goes
    assert worker.submit(("poses", 5))           # only state left to drop: kept, the queue grows
    gate.set()
    deadline = time.monotonic() + 5
    while not worker.idle and time.monotonic() < deadline:
        time.sleep(0.01)
    assert handled == [("candidate", 0), ("views", 1), ("first", 4), ("poses", 5)]
    assert node.stats.get("w.dropped") == 2
    node.destroy_node()


def test_worker_survives_a_failing_item_and_counts_the_error(context: Context) -> None:
    node = UnposeNode("test_worker_errors", context=context)
    done: list[int] = []

    def handler(items: list[int]) -> None:
        if items[0] == 0:
            msg = "bad item"
            raise ValueError(msg)
        done.extend(items)

    worker = node.make_worker("w", handler, capacity=4)
    for i in (0, 1, 2):
        worker.submit(i)
    deadline = time.monotonic() + 5
    while len(done) < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert done == [1, 2] and node.stats.get("w.errors") == 1
    assert set(node.snapshot()["timings_ms"]) == {"w"}
    node.destroy_node()


def test_declare_config_mirrors_nested_fields_and_applies_overrides(context: Context) -> None:
    node = UnposeNode("test_params", context=context, parameter_overrides=[
        Parameter("session.mapping.init_budget", value=777), Parameter("session.prior", value="none"),
        Parameter("session.alignment.icp_distances", value=[0.1, 0.05])])
    cfg = node.declare_config("session", SessionConfig())
    assert cfg.mapping.init_budget == 777 and cfg.prior == "none"
    assert cfg.alignment.icp_distances == (0.1, 0.05)
    assert cfg.tracker.min_pixels == SessionConfig().tracker.min_pixels
    assert node.get_parameter("session.mapping.lr_means").value == SessionConfig().mapping.lr_means
    node.destroy_node()


def _flatten(table: dict, prefix: str = "") -> set[str]:
    keys: set[str] = set()
    for k, v in table.items():
        keys |= _flatten(v, f"{prefix}{k}.") if isinstance(v, dict) else {prefix + k}
    return keys


def test_every_key_of_the_parameter_file_is_declared_by_its_nodes(context: Context) -> None:
    params = yaml.safe_load((ROOT / "unpose_ros" / "params" / "unpose.yaml").read_text())
    declared: dict[str, set[str]] = {}
    for name in NODES:
        node = node_class(name)(context=context)
        declared[node.get_name()] = set(node._parameters)  # noqa: SLF001
        node.destroy_node()
    everyone = set.union(*declared.values())
    assert _flatten(params["/**"]["ros__parameters"]) <= everyone
    for node_name, section in params.items():
        if node_name != "/**":
            assert _flatten(section["ros__parameters"]) <= declared[node_name], node_name


def test_real_keyframe_is_cropped_to_its_mask_and_keeps_its_geometry() -> None:
    rng = np.random.default_rng(0)
    h, w = 120, 160
    mask = np.zeros((h, w), bool)
    mask[40:60, 70:100] = True
    depth = rng.uniform(0.5, 1.0, (h, w)).astype(np.float32)
    intr = CameraIntrinsics(w, h, 200.0, 210.0, 80.0, 60.0)
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.0, -0.7]
    kf = Keyframe(rng.integers(0, 255, (h, w, 3), dtype=np.uint8), depth, mask, intr, T)
    msg = messages.keyframe_to_msg(kf, object_id=3, keyframe_id=0, stamp_ns=5, frame_id="cam", crop_pad_px=8)
    back = messages.keyframe_from_msg(msg)
    assert back.depth.shape == (20 + 16, 30 + 16)
    assert (back.intrinsics.cx, back.intrinsics.cy) == (80.0 - 62, 60.0 - 32)
    # the pixel (v=50, u=85) is the same ray and depth after the crop
    assert back.depth[50 - 32, 85 - 62] == depth[50, 85] and back.mask.sum() == mask.sum()
    np.testing.assert_allclose(back.T_object_camera, T, atol=1e-12)
    assert not back.is_virtual and not back.orthographic and back.certainty is None


def test_virtual_keyframe_roundtrip_keeps_certainty_and_projection() -> None:
    rng = np.random.default_rng(1)
    cert = rng.uniform(size=(64, 64)).astype(np.float32)
    kf = Keyframe(np.zeros((64, 64, 3), np.uint8), np.ones((64, 64), np.float32), np.ones((64, 64), bool),
                  CameraIntrinsics(64, 64, 400.0, 400.0, 31.5, 31.5), np.eye(4), cert, is_virtual=True,
                  orthographic=True)
    msg = messages.keyframe_to_msg(kf, object_id=1, keyframe_id=4, stamp_ns=0, frame_id="cam")
    assert msg.ortho_extent == pytest.approx(64 / 400.0)
    back = messages.keyframe_from_msg(msg)
    assert back.is_virtual and back.orthographic and back.depth.shape == (64, 64)
    np.testing.assert_array_equal(back.certainty, cert)


def test_keyframe_with_disagreeing_image_sizes_is_rejected() -> None:
    kf = Keyframe(np.zeros((8, 8, 3), np.uint8), np.ones((8, 8), np.float32), np.ones((8, 8), bool),
                  CameraIntrinsics(8, 8, 10.0, 10.0, 4.0, 4.0), np.eye(4))
    msg = messages.keyframe_to_msg(kf, object_id=1, keyframe_id=0, stamp_ns=0, frame_id="cam")
    msg.depth = cv.image_msg(np.ones((4, 8), np.float32), "32FC1")
    with pytest.raises(ImageError, match="sizes disagree"):
        messages.keyframe_from_msg(msg)


def test_field_message_roundtrip_and_count_check() -> None:
    rng = np.random.default_rng(2)
    arrays = GaussianArrays(rng.normal(size=(50, 3)).astype(np.float32), rng.uniform(size=50).astype(np.float32),
                            rng.uniform(size=(50, 3)).astype(np.float32), rng.uniform(size=50).astype(np.float32))
    msg = messages.field_to_msg(arrays, object_id=7, version=3, stamp_ns=9)
    assert msg.header.frame_id == "unpose/object_7" and msg.count == 50
    back = messages.field_from_msg(msg)
    for name in ("means", "radii", "colors", "opacities"):
        np.testing.assert_array_equal(getattr(back, name), getattr(arrays, name))
    msg.count = 49
    with pytest.raises(ValueError, match="disagrees"):
        messages.field_from_msg(msg)


def test_candidate_ids_never_collide_with_prior_ids() -> None:
    a = messages.candidate_keyframe_id(1_700_000_000_000_000_000)
    b = messages.candidate_keyframe_id(1_700_000_000_100_000_000)
    assert a != b and min(a, b) >= 1 << 31 and max(a, b) < 1 << 32


def test_model_store_roundtrip_and_a_corrupt_model_is_skipped(tmp_path: Path) -> None:
    store = ModelStore(tmp_path)
    field = GaussianField.from_points(np.random.default_rng(3).normal(size=(60, 3)), np.full((60, 3), 0.5),
                                      np.full(60, 0.01), 0.9)
    store.save(ModelMeta(5, 4, [0, 1, 2], 123), field)
    store.save(ModelMeta(6, 1), field)
    (tmp_path / "object_6" / "field.npz").write_bytes(b"not a zip")
    models, problems = store.load_all()
    assert set(models) == {5} and len(problems) == 1 and "object_6" in problems[0]
    assert models[5].meta == ModelMeta(5, 4, [0, 1, 2], 123)
    np.testing.assert_allclose(models[5].field.means.numpy(), field.means.numpy())


def test_keyed_latch_gives_a_late_joiner_every_objects_latest(context: Context) -> None:
    node = UnposeNode("test_latch", context=context)
    latch = KeyedLatch(node, GaussianFieldMsg, "fields", depth=4)
    empty = GaussianArrays(*(np.zeros((0, 3), np.float32), np.zeros(0, np.float32)) * 2)
    latch.publish(1, messages.field_to_msg(empty, object_id=1, version=1, stamp_ns=0))
    for version in range(1, 10):  # object 2 updates often; object 1 must stay in the history
        latch.publish(2, messages.field_to_msg(empty, object_id=2, version=version, stamp_ns=0))
    late = rclpy.create_node("late_joiner", context=context)
    got: list[GaussianFieldMsg] = []
    late.create_subscription(GaussianFieldMsg, "fields", got.append, latched_qos(4))
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(late)
    deadline = time.monotonic() + 10
    def complete() -> bool:
        return {(m.object_id, m.version) for m in got} >= {(1, 1), (2, 9)}

    while not complete() and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.05)
    assert complete(), sorted((m.object_id, m.version) for m in got)
    executor.shutdown()
    late.destroy_node()
    node.destroy_node()


def test_looped_replay_restamps_every_pass_after_the_last() -> None:
    from rosbags.typesys import Stores, get_typestore  # noqa: PLC0415

    from unpose_ros.replay import loop_shifts, looped, restamp_cdr  # noqa: PLC0415

    ts = get_typestore(Stores.ROS2_JAZZY)
    header, time_t = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    info_t = ts.types["sensor_msgs/msg/CameraInfo"]
    info = ts.deserialize_cdr(bytes(ts.serialize_cdr(info_t(
        header=header(stamp=time_t(sec=5, nanosec=999_000_000), frame_id="cam"), height=480, width=640,
        distortion_model="plumb_bob", d=np.zeros(5), k=np.eye(3).ravel(), r=np.eye(3).ravel(),
        p=np.zeros(12), binning_x=0, binning_y=0,
        roi=ts.types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)),
        info_t.__msgtype__)), info_t.__msgtype__)
    raw = bytes(ts.serialize_cdr(info, info_t.__msgtype__))
    moved = ts.deserialize_cdr(restamp_cdr(raw, 2_500_000), info_t.__msgtype__)
    assert (moved.header.stamp.sec, moved.header.stamp.nanosec) == (6, 1_500_000)
    assert moved.header.frame_id == "cam" and moved.width == 640  # the rest untouched
    groups = [(100, 1000, ["a"]), (200, 1100, ["b"]), (300, 1200, ["c"])]
    out = looped(groups, 3)
    stamps = [g[0] for g in out]
    assert len(out) == 9
    assert stamps == sorted(stamps) and len(set(stamps)) == 9  # strictly increasing across passes
    assert out[3][2] == [("a", 300)]
    assert loop_shifts(groups, 3) == [0, 300, 600]  # the ground truth of every pass moves with it
    assert [g[0] for g in out[3:6]] == [100 + 300, 200 + 300, 300 + 300]


def test_the_tracking_nodes_tf_rotation_sigma_changes_at_run_time_and_refuses_a_non_finite_value(
        context: Context) -> None:
    node = node_class("tracking")(context=context)
    try:
        assert node.tf_rotation_sigma_deg < 0  # not held unless asked
        assert node.set_parameters([Parameter("tf_rotation_sigma_deg", Parameter.Type.DOUBLE, 0.7)])[0].successful
        assert node.tf_rotation_sigma_deg == 0.7
        assert not node.set_parameters([Parameter("tf_rotation_sigma_deg", Parameter.Type.DOUBLE,
                                                  float("nan"))])[0].successful
        assert node.tf_rotation_sigma_deg == 0.7  # the refused value changed nothing
    finally:
        node.destroy_node()
