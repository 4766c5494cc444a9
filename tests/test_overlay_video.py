"""Demo pictures and the demo's scene: overlay video and contact sheet of a recording, multi-object scenes."""

from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np
import pytest

from unpose_core.eval.overlay_video import STATE_COLOURS, draw_frame, read_recording, write_overlays
from unpose_core.interfaces import CameraIntrinsics
from unpose_core.io import bag_messages as bm
from unpose_core.io import topics
from unpose_core.io.bags import BagWriter
from unpose_core.io.bop import BopScene
from unpose_core.io.make_bag import MakeBagConfig, make_bag
from unpose_core.sim.mesh import load_mesh
from unpose_core.sim.noise import DepthNoiseModel
from unpose_core.sim.sequence import SequenceConfig, write_sequence

if TYPE_CHECKING:
    from pathlib import Path

SMALL = CameraIntrinsics(320, 240, 307.5, 307.5, 159.5, 119.5)


def _box(path: Path, size: tuple[float, float, float], seed: int) -> Path:
    from unpose_core._open3d import o3d  # noqa: PLC0415

    box = o3d.geometry.TriangleMesh.create_box(*size).subdivide_midpoint(3)
    box.translate([-s / 2 for s in size])
    box.vertex_colors = o3d.utility.Vector3dVector(np.random.default_rng(seed).uniform(0, 1, (len(box.vertices), 3)))
    o3d.io.write_triangle_mesh(str(path), box)
    return path


@pytest.fixture(scope="module")
def two_box_bag(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, BopScene]:
    root = tmp_path_factory.mktemp("two_boxes")
    a, b = _box(root / "box_a.ply", (0.06, 0.05, 0.04), 0), _box(root / "box_b.ply", (0.04, 0.04, 0.07), 1)
    cfg = SequenceConfig(a, others=(b,), n_frames=6, radius_m=(0.45, 0.5), elevation_deg=(35.0, 40.0),
                         intrinsics=SMALL, seed=2, turns=0.1)
    scene_dir = write_sequence(cfg, root / "data", progress=False)
    make_bag(MakeBagConfig(scene_dir, root / "bag", fps=30.0, png_level=9), progress=False)
    return root / "bag", BopScene(scene_dir)


def test_a_together_scene_annotates_every_object_in_one_row_and_the_camera_sees_them_all(
        two_box_bag: tuple[Path, BopScene]) -> None:
    _, scene = two_box_bag
    assert len(scene.object_ids) == 2
    for im_id in scene.image_ids:
        gts = scene.ground_truth(im_id)
        assert sorted(g.object_id for g in gts) == sorted(scene.object_ids)
        assert all(g.visib_fract > 0.5 for g in gts)  # side by side, not stacked: both mostly visible
    # Set on the table 4 cm apart, not overlapping.
    T0 = {g.object_id: g.T_camera_object for g in scene.ground_truth(scene.image_ids[0])}
    a, b = scene.object_ids
    assert np.linalg.norm(T0[a][:3, 3] - T0[b][:3, 3]) > 0.08


def test_correlated_depth_noise_keeps_its_sigma_and_is_smoother() -> None:
    depth = np.full((120, 160), 0.8, np.float32)
    labels = np.ones(depth.shape, np.uint16)
    sigma = DepthNoiseModel().b_mm_per_m2 * 0.8**2
    for corr in (0.0, 2.0):
        noisy = DepthNoiseModel(correlation_px=corr, p_missing_edge=0, p_missing_interior=0).apply(
            depth, labels, np.random.default_rng(0)).astype(np.float64) - 800.0
        assert noisy.std() == pytest.approx(sigma, rel=0.15)  # 1 mm rounding adds a little
        neighbour = np.corrcoef(noisy[:, :-1].ravel(), noisy[:, 1:].ravel())[0, 1]
        assert (neighbour < 0.1) if corr == 0 else (neighbour > 0.7)


def _recording(path: Path, scene: BopScene, answered: int, *, shift_m: float = 0.0) -> Path:
    """A replay recording: object A tracked (OK), B lost, for the first ``answered`` frames; clouds in model frames."""
    a, b = scene.object_ids
    with BagWriter(path) as bag:
        bag.add_topic("/unpose/objects", "unpose_msgs/msg/ObjectArray")
        bag.add_topic("/unpose/completed_clouds", "sensor_msgs/msg/PointCloud2")
        models = scene.dir.parent.parent / "models"
        for oid in (a, b):
            pts = load_mesh(models / f"obj_{oid:06d}.ply", scale=1e-3).vertices
            bag.write("/unpose/completed_clouds", 1, bm.point_cloud(1, f"unpose/object_{oid}", pts))
        for k, im_id in enumerate(scene.image_ids[:answered]):
            stamp = 1_700_000_000_000_000_000 + round(k * 1e9 / 30)
            states = []
            for oid, state in ((a, 2), (b, 3)):
                T = next(g.T_camera_object for g in scene.ground_truth(im_id) if g.object_id == oid).copy()
                T[0, 3] += shift_m
                states.append(bm.object_state(stamp, topics.CAMERA_FRAME, oid, T, tracking_state=state))
            bag.write("/unpose/objects", stamp + 1, bm.object_array(stamp, topics.CAMERA_FRAME, states))
    return path


def _near(img: np.ndarray, colour: tuple[int, int, int], tol: int = 12) -> np.ndarray:
    return (np.abs(img.astype(np.int32) - np.array(colour)) <= tol).all(axis=-1)


def test_outlines_sit_on_the_objects_in_their_state_colour(two_box_bag: tuple[Path, BopScene], tmp_path: Path) -> None:
    _, scene = two_box_bag
    rec = read_recording(_recording(tmp_path / "rec", scene, answered=3))
    assert len(rec.objects) == 3 and sorted(rec.models) == sorted(scene.object_ids)
    im_id = scene.image_ids[0]
    stamp = min(rec.objects)
    rgb = scene.rgb(im_id)
    drawn = draw_frame(rgb, scene.intrinsics(im_id), rec.objects[stamp], rec.models, "test")
    for oid, state in zip(scene.object_ids, (2, 3), strict=True):
        ys, xs = np.nonzero(_near(drawn, STATE_COLOURS[state]) & ~_near(rgb, STATE_COLOURS[state]))
        truth = scene.label_image(im_id, [oid]) == oid
        ty, tx = np.nonzero(truth)
        assert len(xs) > 50
        # The outline's extent is the object's silhouette's, within a few pixels (the splat radius).
        assert abs(xs.min() - tx.min()) <= 8 and abs(xs.max() - tx.max()) <= 8
        assert abs(ys.min() - ty.min()) <= 8 and abs(ys.max() - ty.max()) <= 8
    # A pose 5 cm off draws the outline 5 cm off: the check above would catch a wrong projection.
    off = read_recording(_recording(tmp_path / "off", scene, answered=1, shift_m=0.05))
    moved = draw_frame(rgb, scene.intrinsics(im_id), off.objects[min(off.objects)], off.models, "test")
    xs_moved = np.nonzero(_near(moved, STATE_COLOURS[2]) & ~_near(rgb, STATE_COLOURS[2]))[1]
    assert xs_moved.mean() - xs.mean() > 0.05 * SMALL.fx / 0.6  # at least the shift at the farthest distance
    # No answer: no outlines, and the banner says so.
    blank = draw_frame(rgb, scene.intrinsics(im_id), None, rec.models, "test")
    assert not (_near(blank, STATE_COLOURS[2]) & ~_near(rgb, STATE_COLOURS[2]))[30:].any()


def test_write_overlays_makes_a_video_of_every_frame_and_a_contact_sheet(two_box_bag: tuple[Path, BopScene],
                                                                         tmp_path: Path) -> None:
    bag, scene = two_box_bag
    out = write_overlays(bag, _recording(tmp_path / "rec", scene, answered=4), tmp_path / "pictures", sheet_frames=4)
    assert (out.frames, out.answered) == (6, 4)
    assert out.video.is_file() and out.video.stat().st_size > 1000
    if out.video.suffix == ".mp4":
        cap = cv2.VideoCapture(str(out.video))
        assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 6
        assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(30.0, rel=0.01)
        cap.release()
    sheet = cv2.imread(str(out.sheet))
    assert sheet.shape == (240, 4 * 320, 3)  # four frames, one row of 320 px tiles
    # A looped replay: every pass drawn; only the first pass was answered in this recording.
    looped = write_overlays(bag, tmp_path / "rec", tmp_path / "looped", loops=2)
    assert (looped.frames, looped.answered) == (12, 4)

