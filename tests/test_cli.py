"""Command-line tools: make-bag from a BOP scene, bag-info, and the demo across processes."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import ROOT, SAMPLE_BAG

from unpose_core.io import topics
from unpose_core.io.bags import BagReader
from unpose_core.io.bop import BopScene
from unpose_core.io.errors import DatasetError
from unpose_core.io.make_bag import MakeBagConfig, make_bag
from unpose_core.io.rgbd_stream import iter_bag_frames
from unpose_core.io.sync import SyncStats

UNPOSE = [sys.executable, "-m", "unpose_ros.cli"]
DEMO_BAG = ROOT / "bags" / "ycb_table"


@pytest.mark.parametrize(("images", "storage"), [("both", "mcap"), ("raw", "sqlite3")])
def test_make_bag_reproduces_the_bop_scene(tmp_path: Path, lmo_scene: Path, images: str, storage: str) -> None:
    out = tmp_path / "bag"
    counts = make_bag(MakeBagConfig(lmo_scene, out, (1, 11), max_frames=3, stride=2, images=images,  # type: ignore[arg-type]
                                    storage=storage), progress=False)  # type: ignore[arg-type]
    assert counts[topics.GROUND_TRUTH] == 3
    scene = BopScene(lmo_scene)
    im_ids = scene.image_ids[0:6:2]
    frames = list(iter_bag_frames(out, stats=(stats := SyncStats())))
    assert len(frames) == 3 and stats.total_dropped == 0
    for frame, im_id in zip(frames, im_ids, strict=True):
        np.testing.assert_array_equal(frame.color, scene.rgb(im_id))  # raw topics are picked first
        np.testing.assert_allclose(frame.depth, scene.depth(im_id), atol=1e-6)
        np.testing.assert_array_equal(frame.labels, scene.label_image(im_id, [1, 11]))
        assert frame.object_ids() == [1, 11]
    with BagReader(out) as bag:
        gt = bag.deserialize(next(bag.messages([topics.GROUND_TRUTH])))
    T = scene.ground_truth(im_ids[0])[0].T_camera_object
    pos = gt.objects[0].pose.pose.position  # type: ignore[attr-defined]
    np.testing.assert_allclose([pos.x, pos.y, pos.z], T[:3, 3], atol=1e-9)
    assert gt.objects[0].bbox_size.x > 0.01  # type: ignore[attr-defined]


def test_make_bag_rejects_unknown_object_listing_present_ones(tmp_path: Path, lmo_scene: Path) -> None:
    with pytest.raises(DatasetError, match=r"objects \[99\] are not annotated .* present: \[1, 10, 11\]"):
        make_bag(MakeBagConfig(lmo_scene, tmp_path / "bag", (99,)), progress=False)


def test_bop_scene_names_missing_file_and_key(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="does not exist"):
        BopScene(tmp_path / "none")
    (tmp_path / "scene_camera.json").write_text('{"0": {"depth_scale": 1.0}}')
    with pytest.raises(DatasetError, match="missing file .*scene_gt.json"):
        BopScene(tmp_path)
    (tmp_path / "scene_gt.json").write_text("{not json")
    with pytest.raises(DatasetError, match="malformed JSON in .*scene_gt.json"):
        BopScene(tmp_path)
    (tmp_path / "scene_gt.json").write_text('{"0": [{"cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1]}]}')
    with pytest.raises(DatasetError, match="scene_gt.json: missing key 'cam_t_m2c'"):
        BopScene(tmp_path).ground_truth(0)


def test_bag_info_lists_topics_and_sync() -> None:
    out = subprocess.run([*UNPOSE, "bag-info", str(SAMPLE_BAG)], capture_output=True, text=True, check=True,
                         cwd=ROOT)
    assert "unpose_msgs/msg/ObjectArray" in out.stdout
    assert "RGB-D + mask frames: 150; sync: 150 groups, dropped: none" in out.stdout


def test_bag_info_on_missing_bag_exits_2_with_message(tmp_path: Path) -> None:
    out = subprocess.run([*UNPOSE, "bag-info", str(tmp_path / "x")], capture_output=True, text=True, check=False)
    assert out.returncode == 2 and "does not exist" in out.stdout


def test_demo_replays_the_30hz_bag_in_real_time_and_draws_what_the_graph_said(ros_env: dict[str, str],
                                                                               tmp_path: Path) -> None:
    out = subprocess.run([*UNPOSE, "demo", "--timeout", "150", "--loops", "1", "--out", str(tmp_path)], capture_output=True,
                         text=True, env=ros_env, check=False, timeout=200)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "all messages arrived and decoded" in out.stdout
    assert "values [2, 14, 15]" in out.stdout
    assert "at rate 1.0" in out.stdout
    # ADD / ADD-S against the ground-truth models shipped with the bag, not the reconstruction.
    assert f"scoring against ground-truth models in {DEMO_BAG / 'models'}" in out.stdout
    assert "reconstruction (" not in out.stdout
    assert "Traceback" not in out.stderr
    results = json.loads((tmp_path / "results.json").read_text())
    assert results["frames"] == 300 and results["frames_with_output"] > 0
    sheet = cv2.imread(str(tmp_path / "contact_sheet.png"))
    assert sheet is not None and sheet.shape[1] == 4 * 320
    video = next(tmp_path.glob("overlay.*"))
    assert video.stat().st_size > 100_000


def test_demo_replays_the_real_image_bag_across_processes_with_nothing_lost(ros_env: dict[str, str]) -> None:
    out = subprocess.run([*UNPOSE, "demo", "--bag", str(SAMPLE_BAG), "--rate", "0", "--max-frames", "4",
                          "--timeout", "120", "--no-video"], capture_output=True, text=True, env=ros_env,
                         check=False, timeout=180)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "all messages arrived and decoded" in out.stdout
    assert "values [1, 10, 11]" in out.stdout
    assert f"scoring against ground-truth models in {SAMPLE_BAG / 'models'}" in out.stdout
    assert "Traceback" not in out.stderr


def test_player_reports_missing_topic_clearly(ros_env: dict[str, str]) -> None:
    out = subprocess.run([*UNPOSE, "play", str(SAMPLE_BAG), "--topics", "/nope", "--wait-for-subscribers", "0"],
                         capture_output=True, text=True, env=ros_env, check=False, timeout=60)
    assert out.returncode == 2 and "lacks topics ['/nope']" in out.stdout


def test_unknown_subcommand_prints_usage() -> None:
    out = subprocess.run([*UNPOSE, "frobnicate"], capture_output=True, text=True, check=False)
    assert out.returncode == 2 and "make-bag" in out.stdout


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_monitor_stops_on_signal_with_a_report_and_no_traceback(ros_env: dict[str, str], tmp_path: Path,
                                                               sig: signal.Signals) -> None:
    ready = tmp_path / "ready"
    proc = subprocess.Popen([*UNPOSE, "monitor", "/x:sensor_msgs/msg/Image", "--ready-file", str(ready)],
                            env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 30
    while not ready.exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0
    assert "| /x | sensor_msgs/msg/Image | 0 |" in out
    assert "Traceback" not in err


def _tiny_bop_scene(root: Path, n: int = 3) -> Path:
    """A BOP scene of ``n`` 16x12 images with one object (id 5), written with OpenCV."""
    import json  # noqa: PLC0415

    import cv2  # noqa: PLC0415

    for sub in ("rgb", "depth", "mask_visib"):
        (root / sub).mkdir(parents=True)
    camera, gt = {}, {}
    for i in range(n):
        cv2.imwrite(str(root / "rgb" / f"{i:06d}.png"), np.full((12, 16, 3), (40 * i) % 256, np.uint8))
        cv2.imwrite(str(root / "depth" / f"{i:06d}.png"), np.full((12, 16), 600, np.uint16))
        mask = np.zeros((12, 16), np.uint8)
        mask[3:9, 4:12] = 255
        cv2.imwrite(str(root / "mask_visib" / f"{i:06d}_000000.png"), mask)
        camera[str(i)] = {"cam_K": [20.0, 0, 7.5, 0, 20.0, 5.5, 0, 0, 1], "depth_scale": 1.0}
        gt[str(i)] = [{"cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [0, 0, 600], "obj_id": 5}]
    (root / "scene_camera.json").write_text(json.dumps(camera))
    (root / "scene_gt.json").write_text(json.dumps(gt))
    return root


def _make_bag_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*UNPOSE, "make-bag", *args], capture_output=True, text=True, check=False, timeout=120)


def test_make_bag_writes_a_complete_bag_and_leaves_no_staging_folder(tmp_path: Path) -> None:
    scene = _tiny_bop_scene(tmp_path / "scene")
    out = _make_bag_cli(str(scene), str(tmp_path / "bag"), "--images", "raw")
    assert out.returncode == 0, out.stderr
    assert len(list(iter_bag_frames(tmp_path / "bag"))) == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bag", "scene"]


def test_make_bag_with_a_missing_image_leaves_no_partial_bag(tmp_path: Path) -> None:
    """Before, the bag of the frames written so far was left behind, and bag-info called it valid."""
    scene = _tiny_bop_scene(tmp_path / "scene")
    (scene / "rgb" / "000001.png").unlink()
    with pytest.raises(DatasetError, match=r"missing image .*rgb/000001\.png"):
        make_bag(MakeBagConfig(scene, tmp_path / "bag"), progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene"]
    out = _make_bag_cli(str(scene), str(tmp_path / "bag"))
    assert out.returncode == 2
    assert not (tmp_path / "bag").exists()
    assert "missing image" in out.stderr and "no bag written" in out.stderr


@pytest.mark.parametrize("fault", ["missing_scene", "bad_json", "output_exists", "no_output_folder"])
def test_make_bag_turns_expected_errors_into_one_line_and_exit_2(tmp_path: Path, fault: str) -> None:
    scene = _tiny_bop_scene(tmp_path / "scene", n=1)
    out_dir = tmp_path / "bag"
    expected = {"missing_scene": "does not exist", "bad_json": "malformed JSON", "output_exists": "already exists",
                "no_output_folder": "does not exist"}[fault]
    if fault == "missing_scene":
        scene = tmp_path / "nowhere"
    elif fault == "bad_json":
        (scene / "scene_gt.json").write_text("{not json")
    elif fault == "output_exists":
        out_dir.mkdir()
    else:
        out_dir = tmp_path / "missing" / "bag"
    out = _make_bag_cli(str(scene), str(out_dir))
    assert out.returncode == 2, out.stderr
    assert "Traceback" not in out.stderr
    lines = [line for line in out.stderr.splitlines() if line.startswith("unpose make-bag:")]
    assert len(lines) == 1 and expected in lines[0], out.stderr
    assert not any(p.name.startswith(".bag.partial") for p in tmp_path.rglob("*"))


def test_make_bag_on_a_full_disk_is_one_line_and_leaves_nothing(tmp_path: Path) -> None:
    """A 64 KiB tmpfs (root only) cannot hold 20 raw frames: exit 2, no bag, no staging folder."""
    scene = _tiny_bop_scene(tmp_path / "scene", n=20)
    disk = tmp_path / "disk"
    disk.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(disk)],  # noqa: S607
                      capture_output=True, check=False).returncode != 0:
        pytest.skip("cannot mount a tmpfs (needs root)")
    try:
        out = _make_bag_cli(str(scene), str(disk / "bag"), "--images", "both")
        left = sorted(p.name for p in disk.iterdir())
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)  # noqa: S607
    assert out.returncode == 2, out.stderr
    assert "Traceback" not in out.stderr and "No space left on device" in out.stderr, out.stderr
    assert left == []
