"""The tabletop segmenter on synthetic scenes of the simulator and on real RealSense frames."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
from conftest import SHARED_DATA

from unpose_core.interfaces import CameraIntrinsics
from unpose_core.segmentation import SegmentationError, SegmenterConfig, TabletopSegmenter, TrackIdConfig
from unpose_core.segmentation.cli import read_camera
from unpose_core.segmentation.config import PlaneConfig
from unpose_core.segmentation.synthetic import camera_pose, make_scene, render

REALSENSE = SHARED_DATA / "realsense_frames"


@pytest.fixture(scope="module")
def scene():
    return make_scene()


@pytest.fixture(scope="module")
def view(scene):
    return render(scene, camera_pose())


def _match(labels, truth):
    """Segmenter id -> (ground-truth id of most of its pixels, IoU with that object, share on the table)."""
    out = {}
    for object_id in np.unique(labels[labels > 0]):
        mask = labels == object_id
        ids, counts = np.unique(truth[mask], return_counts=True)
        gt = int(ids[np.argmax(counts)])
        gt_mask = truth == gt
        iou = (mask & gt_mask).sum() / (mask | gt_mask).sum()
        out[int(object_id)] = (gt, float(iou), float((truth[mask] == 0).mean()))
    return out


def test_segmenter_finds_each_object_on_the_table_and_not_the_table(scene, view):
    result = TabletopSegmenter().segment(view.depth, view.intrinsics)
    matches = _match(result.labels, view.labels)
    assert result.labels.dtype == np.uint16
    assert len(result.objects) == len(scene.meshes)
    assert sorted(gt for gt, _, _ in matches.values()) == sorted(scene.meshes)
    assert all(iou > 0.7 for _, iou, _ in matches.values()), matches
    assert all(on_table < 0.05 for _, _, on_table in matches.values()), matches
    assert result.plane is not None
    assert result.plane.inlier_fraction > 0.3
    assert set(result.entered) == set(result.object_ids)


def test_object_records_describe_the_clusters(scene, view):
    result = TabletopSegmenter().segment(view.depth, view.intrinsics)
    for obj in result.objects:
        mask = result.labels == obj.object_id
        x, y, w, h = obj.bbox_px
        assert obj.pixel_count == int(mask.sum())
        assert mask[y: y + h, x: x + w].sum() == obj.pixel_count
        assert 0.03 < obj.height_m < 0.25
        assert obj.size_m.max() < 0.3
    assert set(result.timings_ms) == {"plane", "cluster", "ids", "total"}


def test_ids_stay_the_same_across_a_small_camera_motion(scene):
    segmenter = TabletopSegmenter()
    first = None
    for k in range(4):
        frame = render(scene, camera_pose(-90.0 + 1.5 * k, 45.0 + 0.5 * k, 0.9 - 0.01 * k), noise_seed=k)
        result = segmenter.segment(frame.depth, frame.intrinsics)
        to_truth = {sid: gt for sid, (gt, _, _) in _match(result.labels, frame.labels).items()}
        if first is None:
            first = to_truth
        else:
            assert to_truth == first
            assert result.entered == ()
            assert result.left == ()
    assert segmenter.ids.entered_total == len(scene.meshes)


def test_an_object_that_leaves_is_counted_and_a_brief_dropout_keeps_its_id(scene):
    config = SegmenterConfig(ids=TrackIdConfig(max_missing_frames=2))
    segmenter = TabletopSegmenter(config)
    pose = camera_pose()
    start = segmenter.segment(render(scene, pose).depth, scene.intrinsics)
    truth = render(scene, pose).labels
    leaving = next(sid for sid, (gt, _, _) in _match(start.labels, truth).items() if gt == 3)
    # one frame without it: still tracked, same id when it is back
    gone = render(scene, pose, hidden=[3], noise_seed=1)
    assert leaving not in segmenter.segment(gone.depth, scene.intrinsics).object_ids
    back = segmenter.segment(render(scene, pose, noise_seed=2).depth, scene.intrinsics)
    assert leaving in back.object_ids
    assert back.entered == ()
    # away for longer than max_missing_frames: counted as left, once
    left = []
    for k in range(4):
        left += segmenter.segment(render(scene, pose, hidden=[3], noise_seed=3 + k).depth, scene.intrinsics).left
    assert left == [leaving]
    assert segmenter.ids.left_total == 1
    returned = segmenter.segment(render(scene, pose, noise_seed=9).depth, scene.intrinsics)
    assert len(returned.entered) == 1
    assert returned.entered[0] not in start.object_ids  # a new id, never a reused one


def test_a_steady_camera_follows_the_plane_and_a_moved_one_searches_again(scene):
    following = TabletopSegmenter(SegmenterConfig(plane=PlaneConfig(search_every=5)))
    searching = TabletopSegmenter(SegmenterConfig(plane=PlaneConfig(keep_previous_fraction=0.0)))
    for k in range(6):  # the same view, fresh sensor noise: one search, then the plane is followed ...
        frame = render(scene, camera_pose(), noise_seed=k)
        followed, searched = following.segment(frame.depth, frame.intrinsics), searching.segment(frame.depth,
                                                                                                frame.intrinsics)
        assert followed.plane is not None and searched.plane is not None
        assert abs(followed.plane.normal @ searched.plane.normal) > 0.9999
        assert (followed.labels == searched.labels).mean() > 0.995
    assert searching.plane_searches == 6
    assert following.plane_searches == 2  # ... and searched again after search_every (5) frames
    # the camera looks at the table from somewhere else: the old plane lost its support, so a search
    moved = render(scene, camera_pose(0.0, 70.0, 0.7), noise_seed=7)
    result = following.segment(moved.depth, moved.intrinsics)
    assert following.plane_searches == 3
    assert result.plane is not None
    assert len(result.objects) == len(scene.meshes)


def test_frame_without_a_table_gives_empty_labels_and_wrong_sizes_raise(view):
    segmenter = TabletopSegmenter()
    empty = segmenter.segment(np.zeros_like(view.depth), view.intrinsics)
    assert empty.plane is None
    assert not empty.labels.any()
    with pytest.raises(SegmentationError, match="depth is 320x240 but the camera is 640x480"):
        segmenter.segment(np.zeros((240, 320), np.float32), view.intrinsics)


def test_confirm_frames_keeps_a_new_cluster_out_until_it_was_seen_twice(view):
    segmenter = TabletopSegmenter(SegmenterConfig(ids=TrackIdConfig(confirm_frames=2)))
    first = segmenter.segment(view.depth, view.intrinsics)
    second = segmenter.segment(view.depth, view.intrinsics)
    assert not first.labels.any()
    assert len(second.objects) == 6
    assert len(second.entered) == 6


def test_camera_json_forms(tmp_path):
    plain = tmp_path / "k.json"
    plain.write_text(json.dumps({"fx": 600.0, "fy": 601.0, "cx": 320.0, "cy": 240.0, "width": 640, "height": 480}))
    bop = tmp_path / "scene_camera.json"
    bop.write_text(json.dumps({"0": {"cam_K": [600.0, 0, 320.0, 0, 601.0, 240.0, 0, 0, 1], "depth_scale": 1.0}}))
    realsense = tmp_path / "camera_params.json"
    realsense.write_text(json.dumps({"img_width": 640, "img_height": 480, "fx": 600.0, "fy": 601.0,
                                     "x_offset": 320.0, "y_offset": 240.0}))
    expected = CameraIntrinsics(640, 480, 600.0, 601.0, 320.0, 240.0)
    for path in (plain, bop, realsense):
        assert read_camera(path, 640, 480) == expected
    with pytest.raises(SegmentationError, match="is for 640x480 images but the depth image is 320x240"):
        read_camera(plain, 320, 240)


def test_segment_cli_writes_labels_and_overlay_and_fails_in_one_line(tmp_path, view):
    color, depth, camera = tmp_path / "c.png", tmp_path / "d.png", tmp_path / "k.json"
    cv2.imwrite(str(color), cv2.cvtColor(view.color, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(depth), np.rint(view.depth * 1000).astype(np.uint16))
    intr = view.intrinsics
    camera.write_text(json.dumps({"cam_K": intr.K.reshape(-1).tolist()}))
    out = tmp_path / "out"
    cli = [sys.executable, "-m", "unpose_ros.cli", "segment"]
    done = subprocess.run([*cli, "--color", str(color), "--depth", str(depth), "--camera-info", str(camera),
                           "--out", str(out)], capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stderr
    labels = cv2.imread(str(out / "labels.png"), cv2.IMREAD_UNCHANGED)
    overlay = cv2.imread(str(out / "overlay.png"))
    assert labels.dtype == np.uint16
    assert len(np.unique(labels[labels > 0])) == 6
    assert overlay.shape == (480, 640, 3)
    assert len(json.loads((out / "objects.json").read_text())["objects"]) == 6
    np.save(tmp_path / "d.npy", view.depth)
    from_npy = subprocess.run([*cli, "--color", str(color), "--depth", str(tmp_path / "d.npy"), "--camera-info",
                               str(camera), "--out", str(tmp_path / "npy")], capture_output=True, text=True,
                              timeout=120, check=False)
    assert from_npy.returncode == 0, from_npy.stderr
    bad = tmp_path / "bad.json"
    bad.write_text("{fx: 1")
    for args, message in (([str(tmp_path / "missing.png"), str(camera)], "does not exist"),
                          ([str(depth), str(bad)], "cannot read")):
        failed = subprocess.run([*cli, "--color", str(color), "--depth", args[0], "--camera-info", args[1],
                                 "--out", str(tmp_path / "x")], capture_output=True, text=True, timeout=120,
                                check=False)
        assert failed.returncode == 2
        assert len(failed.stderr.strip().splitlines()) == 1
        assert message in failed.stderr


@pytest.mark.parametrize("frame", [0, 1, 2, 3])
def test_realsense_frames_show_at_least_three_objects_and_never_the_table(frame):
    if not REALSENSE.is_dir():
        pytest.skip(f"real RealSense frames not found at {REALSENSE} (set UNPOSE_SHARED_DATA)")
    params = json.loads((REALSENSE / "camera_params.json").read_text())
    intr = CameraIntrinsics(params["img_width"], params["img_height"], params["fx"], params["fy"],
                            params["x_offset"], params["y_offset"])
    depth = cv2.imread(str(REALSENSE / f"{frame:06d}-depth.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000
    segmenter = TabletopSegmenter()
    result = segmenter.segment(depth, intr)
    assert result.plane is not None
    assert len(result.objects) >= 3
    # the table: its inlier pixels stay background, and no cluster is table-sized or flat on it
    rays = segmenter._ray_factors(intr)  # noqa: SLF001
    points = np.concatenate([rays * depth[..., None], depth[..., None]], axis=-1)
    on_table = (depth > 0) & (np.abs(result.plane.height(points.reshape(-1, 3))).reshape(depth.shape) < 0.005)
    assert (result.labels[on_table] > 0).mean() < 0.01
    assert all(o.size_m[:2].max() < 0.6 for o in result.objects)
    assert all(o.height_m > 0.02 for o in result.objects)


def test_the_prior_stage_initialises_an_object_from_a_real_frame_with_the_segmenter_mask():
    if not REALSENSE.is_dir():
        pytest.skip(f"real RealSense frames not found at {REALSENSE} (set UNPOSE_SHARED_DATA)")
    from unpose_core.interfaces import RgbdFrame  # noqa: PLC0415
    from unpose_core.pipeline import PriorStage, SessionConfig  # noqa: PLC0415

    params = json.loads((REALSENSE / "camera_params.json").read_text())
    intr = CameraIntrinsics(params["img_width"], params["img_height"], params["fx"], params["fy"],
                            params["x_offset"], params["y_offset"])
    depth = cv2.imread(str(REALSENSE / "000001-depth.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000
    color = cv2.cvtColor(cv2.imread(str(REALSENSE / "000001-color.png")), cv2.COLOR_BGR2RGB)
    result = TabletopSegmenter().segment(depth, intr)
    biggest = max(result.objects, key=lambda o: o.pixel_count)
    mask = result.labels == biggest.object_id
    init = PriorStage(SessionConfig()).initialize(RgbdFrame(0, "camera", color, depth, intr), mask)
    assert init.ok, init.reason
    assert init.reason == ""  # the prior was used: its views aligned to the real cloud
    assert len(init.virtual) == 6
    assert init.real is not None
    assert init.real.mask.sum() > 0.8 * mask.sum()  # the robust mask kept most of a segmenter mask
