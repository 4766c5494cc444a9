"""Bags: write then read back in both storages; the sample bag synchronizes; bad bags fail clearly."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import SAMPLE_BAG

from unpose_core.interfaces import CameraIntrinsics
from unpose_core.io import bag_messages as bm
from unpose_core.io import topics
from unpose_core.io.bags import BagReader, BagWriter
from unpose_core.io.errors import BagError
from unpose_core.io.messages import depth_from_msg, rgb_from_msg, stamp_to_ns
from unpose_core.io.rgbd_stream import iter_bag_frames
from unpose_core.io.sync import SyncStats

INTR = CameraIntrinsics(8, 6, 50.0, 51.0, 3.5, 2.5)


def write_small_bag(path: Path, storage: str, n: int = 4) -> None:
    with BagWriter(path, storage) as bag:  # type: ignore[arg-type]
        for t, typ in ((topics.COLOR, "sensor_msgs/msg/Image"), (topics.DEPTH, "sensor_msgs/msg/Image"),
                       (topics.CAMERA_INFO, "sensor_msgs/msg/CameraInfo"), (topics.MASK, "sensor_msgs/msg/Image"),
                       (topics.GROUND_TRUTH, "unpose_msgs/msg/ObjectArray")):
            bag.add_topic(t, typ)
        for i in range(n):
            stamp = 1_000_000_000 + i * 100_000_000
            rgb = np.full((6, 8, 3), i, np.uint8)
            depth = np.full((6, 8), 500 + i, np.uint16)
            labels = np.zeros((6, 8), np.uint16)
            labels[2:4, 2:5] = 7
            T = np.eye(4)
            T[:3, 3] = [0.1 * i, 0, 0.6]
            bag.write(topics.COLOR, stamp, bm.image(stamp, "cam", rgb, "rgb8"))
            bag.write(topics.DEPTH, stamp, bm.image(stamp, "cam", depth, "16UC1"))
            bag.write(topics.CAMERA_INFO, stamp, bm.camera_info(stamp, "cam", INTR))
            bag.write(topics.MASK, stamp, bm.image(stamp, "cam", labels, "mono16"))
            bag.write(topics.GROUND_TRUTH, stamp, bm.object_array(stamp, "cam", [bm.object_state(stamp, "cam", 7, T)]))


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_write_then_read_back_both_storages(tmp_path: Path, storage: str) -> None:
    write_small_bag(tmp_path / "bag", storage)
    with BagReader(tmp_path / "bag") as bag:
        assert bag.topics[topics.GROUND_TRUTH] == ("unpose_msgs/msg/ObjectArray", 4)
        msgs = list(bag.messages([topics.COLOR, topics.DEPTH, topics.GROUND_TRUTH]))
        assert len(msgs) == 12
        decoded = [bag.deserialize(m) for m in msgs]
    colours = [rgb_from_msg(d) for m, d in zip(msgs, decoded, strict=True) if m.topic == topics.COLOR]
    assert [int(c[0, 0, 0]) for c in colours] == [0, 1, 2, 3]
    depth = next(depth_from_msg(d) for m, d in zip(msgs, decoded, strict=True) if m.topic == topics.DEPTH)
    np.testing.assert_allclose(depth, 0.5)
    gt = [d for m, d in zip(msgs, decoded, strict=True) if m.topic == topics.GROUND_TRUTH]
    assert gt[3].objects[0].object_id == 7  # type: ignore[attr-defined]
    assert gt[3].objects[0].pose.pose.position.x == pytest.approx(0.3)  # type: ignore[attr-defined]
    assert stamp_to_ns(gt[0].header.stamp) == 1_000_000_000  # type: ignore[attr-defined]


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_frames_of_a_written_bag_synchronize(tmp_path: Path, storage: str) -> None:
    write_small_bag(tmp_path / "bag", storage)
    stats = SyncStats()
    frames = list(iter_bag_frames(tmp_path / "bag", stats=stats))
    assert len(frames) == 4 and stats.total_dropped == 0
    assert frames[2].intrinsics.fx == 50.0 and frames[2].object_ids() == [7]


def test_sample_bag_frames_synchronize_with_no_drop() -> None:
    stats = SyncStats()
    frames = list(iter_bag_frames(SAMPLE_BAG, stats=stats))
    with BagReader(SAMPLE_BAG) as bag:
        expected = bag.topics[topics.COLOR + topics.COMPRESSED_SUFFIX][1]
    assert len(frames) == expected == 150
    assert stats.total_dropped == 0, stats.summary()
    first = frames[0]
    assert first.color.shape == (480, 640, 3) and first.depth.dtype == np.float32
    assert first.object_ids() == [1, 10, 11]
    assert 0.3 < float(np.median(first.depth[first.labels == 11])) < 1.5
    assert first.frame_id == topics.CAMERA_FRAME


def test_missing_bag_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(BagError, match="does not exist"):
        BagReader(tmp_path / "nope")


def test_bag_without_requested_topics_names_what_is_missing_and_present(tmp_path: Path) -> None:
    write_small_bag(tmp_path / "bag", "mcap")
    with BagReader(tmp_path / "bag") as bag, pytest.raises(BagError, match=r"lacks topics \['/x'\]; it has"):
        list(bag.messages(["/x"]))


def test_truncated_mcap_bag_is_a_clear_error(tmp_path: Path) -> None:
    shutil.copytree(SAMPLE_BAG, tmp_path / "bag")
    mcap = next((tmp_path / "bag").glob("*.mcap"))
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) // 2])
    with pytest.raises(BagError, match="truncated|cannot open"):
        for _ in iter_bag_frames(tmp_path / "bag"):
            pass


def test_truncated_sqlite3_bag_is_a_clear_error(tmp_path: Path) -> None:
    write_small_bag(tmp_path / "bag", "sqlite3", n=30)
    db = next((tmp_path / "bag").glob("*.db3"))
    db.write_bytes(db.read_bytes()[:4096])
    with pytest.raises(BagError, match="truncated|cannot open"):
        for _ in iter_bag_frames(tmp_path / "bag"):
            pass


def test_writer_refuses_to_overwrite(tmp_path: Path) -> None:
    (tmp_path / "bag").mkdir()
    with pytest.raises(BagError, match="cannot create bag"):
        BagWriter(tmp_path / "bag")
