"""Reference-view protocol, synthetic BOP scenes and the benchmark smoke test (baseline)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from unpose_core._open3d import o3d
from unpose_core.eval.bench import BenchConfig, main, run_bench
from unpose_core.eval.protocol import (
    ObjectSequence,
    OdometryNoise,
    noisy_odometry,
    reference_views,
    select_references,
    select_test_frames,
)
from unpose_core.geometry.pointcloud import rotation_angle_deg
from unpose_core.interfaces import CameraIntrinsics
from unpose_core.io.bop import BopScene, load_models_info
from unpose_core.io.errors import DatasetError
from unpose_core.sim.mesh import load_mesh
from unpose_core.sim.sequence import SequenceConfig, write_sequence

SMALL = CameraIntrinsics(320, 240, 307.5, 307.5, 159.5, 119.5)


def coloured_box(path: Path) -> Path:
    """A 6x4x3 cm box with random vertex colours, as a PLY in metres."""
    box = o3d.geometry.TriangleMesh.create_box(0.06, 0.04, 0.03).subdivide_midpoint(3)
    box.translate([-0.03, -0.02, -0.015])
    rng = np.random.default_rng(0)
    box.vertex_colors = o3d.utility.Vector3dVector(rng.uniform(0, 1, (len(box.vertices), 3)))
    o3d.io.write_triangle_mesh(str(path), box)
    return path


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("syn")
    mesh = coloured_box(root / "box.ply")
    write_sequence(SequenceConfig(mesh, n_frames=12, intrinsics=SMALL, seed=3), root / "data", progress=False)
    return root / "data"


def test_synthetic_scene_reads_back_as_bop_with_consistent_ground_truth(synthetic: Path) -> None:
    scene = BopScene(synthetic / "test" / "000001")
    assert len(scene.image_ids) == 12
    oid = scene.object_ids[0]
    info = load_models_info(synthetic / "models")[oid]
    assert info.diameter == pytest.approx(np.sqrt(0.06**2 + 0.04**2 + 0.03**2), rel=1e-3)
    model = load_mesh(synthetic / "models" / f"obj_{oid:06d}.ply", scale=1e-3)
    im = scene.image_ids[5]
    gt = scene.ground_truth(im)[0]
    depth, mask = scene.depth(im), scene.mask_visib(im, 0)
    # the GT pose puts the model where the depth says it is
    pts = model.vertices @ gt.T_camera_object[:3, :3].T + gt.T_camera_object[:3, 3]
    u = np.rint(pts[:, 0] / pts[:, 2] * SMALL.fx + SMALL.cx).astype(int)
    v = np.rint(pts[:, 1] / pts[:, 2] * SMALL.fy + SMALL.cy).astype(int)
    inside = (u >= 0) & (u < 320) & (v >= 0) & (v < 240)
    assert mask[v[inside], u[inside]].mean() > 0.3  # visible vertices land on the mask
    assert 0.3 < float(np.median(depth[mask > 0])) < 0.9
    assert gt.visib_fract > 0.5


def test_references_surround_the_object_and_are_disjoint_from_tests(synthetic: Path) -> None:
    seq = ObjectSequence(BopScene(synthetic / "test" / "000001"), BopScene(synthetic / "test" / "000001").object_ids[0])
    one = select_references(seq, 1)
    assert one == [seq.image_ids[0]]
    four = select_references(seq, 4)
    assert len(four) == 4 and four == sorted(four) and four[0] == seq.image_ids[0]
    dirs = np.stack([seq.viewing_direction(i) for i in four])
    # farthest-point sampling spreads the views: mean pairwise angle well above a random pick's lower tail
    angles = np.degrees(np.arccos(np.clip(dirs @ dirs.T, -1, 1)))[np.triu_indices(4, 1)]
    assert angles.min() > 30
    tests = select_test_frames(seq, four)
    assert not set(tests) & set(four) and len(tests) == 8


def test_estimated_setting_hides_all_but_the_first_pose_and_odometry_drifts(synthetic: Path) -> None:
    scene = BopScene(synthetic / "test" / "000001")
    seq = ObjectSequence(scene, scene.object_ids[0])
    refs = select_references(seq, 3)
    odo = noisy_odometry(seq, seed=1)
    views = reference_views(seq, refs, "estimated", odo)
    assert views[0].T_object_camera is not None and all(v.T_object_camera is None for v in views[1:])
    true_T_ref0_camera = seq.gt[refs[0]].T_camera_object @ np.linalg.inv(seq.gt[refs[2]].T_camera_object)
    err = np.linalg.norm(views[2].odometry_T_ref0_camera[:3, 3] - true_T_ref0_camera[:3, 3])  # type: ignore[index]
    assert 0 < err < 0.05  # drift is there, and small
    known = reference_views(seq, refs, "known")
    assert all(v.T_object_camera is not None for v in known)
    assert all(v.odometry_rotation_sigma_deg is None for v in known)  # no odometry, no drift to expect


def test_each_reference_carries_the_rotation_error_its_odometry_drifted_by(synthetic: Path) -> None:
    scene = BopScene(synthetic / "test" / "000001")
    seq = ObjectSequence(scene, scene.object_ids[0])
    refs = select_references(seq, 3)
    noise = OdometryNoise(rot_deg_per_10=2.0)
    views = reference_views(seq, refs, "estimated", noisy_odometry(seq, seed=1, noise=noise), noise)
    steps = [seq.image_ids.index(r) - seq.image_ids.index(refs[0]) for r in refs]
    assert steps[1] > 0
    np.testing.assert_allclose([v.odometry_rotation_sigma_deg for v in views], [2.0 * np.sqrt(k / 10) for k in steps])

    # The stated sigma is the walk's RMS angle: over many seeds the drift's angles match it.
    angles = []
    for seed in range(200):
        odo = noisy_odometry(seq, seed=seed, noise=noise)
        drift = np.linalg.inv(odo[refs[0]]) @ odo[refs[-1]]
        true = seq.gt[refs[0]].T_camera_object @ np.linalg.inv(seq.gt[refs[-1]].T_camera_object)
        angles.append(rotation_angle_deg(drift[:3, :3], true[:3, :3]))
    rms = float(np.sqrt(np.mean(np.square(angles))))
    assert rms == pytest.approx(views[-1].odometry_rotation_sigma_deg, rel=0.15)


def test_unknown_object_lists_present_ids(synthetic: Path) -> None:
    scene = BopScene(synthetic / "test" / "000001")
    with pytest.raises(DatasetError, match=r"object 999 is not annotated .* present: \["):
        ObjectSequence(scene, 999)


def test_baseline_benchmark_smoke_recovers_poses_on_a_synthetic_box(synthetic: Path, tmp_path: Path) -> None:
    results = run_bench(BenchConfig("baseline", synthetic, tmp_path, views=(4,), settings=("known", "estimated")))
    assert len(results.runs) == 2
    for run in results.runs:
        assert run.estimation == "per-frame"
        assert run.summary.frames == 8
        assert run.summary.adds_auc > 60, run.summary
        assert run.reconstruction.chamfer_mm < 10
    est = next(r for r in results.runs if r.setting == "estimated")
    assert all(e.errors.trans_mm < 20 for e in est.reference_pose_errors)


@pytest.mark.slow  # about 2 min on 2 shared cores: per-frame registration of every test frame
@pytest.mark.usefixtures("single_torch_thread")
def test_unpose_benchmark_smoke_beats_the_bar_on_a_synthetic_box(synthetic: Path, tmp_path: Path) -> None:
    results = run_bench(BenchConfig("unpose", synthetic, tmp_path, views=(1, 4), settings=("known",)))
    by_n = {run.views: run for run in results.runs}
    for run in by_n.values():
        assert run.summary.failures == 0
        assert run.summary.adds_auc > 70, run.summary
    assert by_n[4].reconstruction.chamfer_mm < 6
    assert by_n[4].summary.add_auc > 50, by_n[4].summary


def test_bench_cli_writes_json_markdown_and_plots(synthetic: Path, tmp_path: Path) -> None:
    assert main(["--dataset", str(synthetic), "--views", "1", "--settings", "known", "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "results.json").read_text())
    assert doc["runs"][0]["frames"][0]["seconds"] > 0
    assert "| baseline | known | 1 | ADD-S AUC |" in (tmp_path / "results.md").read_text()
    assert (tmp_path / "curves.png").stat().st_size > 1000
    assert list(tmp_path.glob("overlay_*.png"))


def test_bench_cli_rejects_unknown_method_and_object(synthetic: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--dataset", str(synthetic), "--method", "nope", "--out", str(tmp_path)]) == 2
    assert "unknown method 'nope'" in capsys.readouterr().out
    assert main(["--dataset", str(synthetic / "test" / "000001"), "--objects", "999", "--out", str(tmp_path)]) == 2
    assert "present" in capsys.readouterr().out


def test_lmo_scene_reads_in_metres(lmo_scene: Path) -> None:
    scene = BopScene(lmo_scene)
    assert len(scene.image_ids) == 200 and scene.object_ids == [1, 10, 11]
    gt = scene.ground_truth(3)
    assert all(0.3 < g.T_camera_object[2, 3] < 1.5 for g in gt)
    info = load_models_info(lmo_scene.parent.parent / "models")
    assert info[10].symmetries_discrete and 0.05 < info[1].diameter < 0.2


def test_bench_skips_and_counts_a_test_frame_it_cannot_read(synthetic: Path, tmp_path: Path) -> None:
    import shutil  # noqa: PLC0415

    data = tmp_path / "data"
    shutil.copytree(synthetic, data)
    scene = next(p for p in (data / "test").iterdir() if p.is_dir())
    rgb = sorted((scene / "rgb").iterdir())
    broken = int(rgb[-1].stem)  # the last frame is a test frame (references come first in time)
    rgb[-1].write_bytes(b"not an image")
    results = run_bench(BenchConfig("baseline", data, tmp_path / "out", views=(1,), settings=("known",)))
    run = results.runs[0]
    assert run.skipped_unreadable == (broken,)
    assert broken not in [f.im_id for f in run.frames]
    assert run.frames  # the other frames were still estimated
    assert run.to_json()["skipped_unreadable"] == [broken]
