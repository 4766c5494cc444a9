"""Symmetry detection on completed models, and published poses kept on one equivalent solution."""

from __future__ import annotations

import itertools
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_prior_embedded_shapes import INTR, box_mesh, cylinder_mesh, l_shape_mesh

from unpose_core.eval.symmetry_report import symmetry_report
from unpose_core.gaussians.field import GaussianArrays
from unpose_core.geometry.pointcloud import rotation_angle_deg
from unpose_core.interfaces import RgbdFrame
from unpose_core.io.bop import ModelInfo
from unpose_core.pipeline.config import SessionConfig
from unpose_core.pipeline.records import ModelRecord
from unpose_core.pipeline.tracking_stage import TrackingStage
from unpose_core.sim.render import render_rgbd
from unpose_core.tracking import ObjectModel, TrackingState
from unpose_core.tracking.symmetry import closest_equivalent, detect_symmetry

if TYPE_CHECKING:
    from unpose_core.sim.mesh import TexturedMesh


def plain(mesh: TexturedMesh) -> TexturedMesh:
    """The mesh in one colour (its sides cannot be told apart)."""
    return replace(mesh, vertex_colors=np.full((len(mesh.vertices), 3), 180, np.uint8), texture=None)


def model_of(mesh: TexturedMesh) -> ObjectModel:
    pts, cols = mesh.sample_surface(30_000, seed=0)
    return ObjectModel.from_points(pts, cols)


def test_a_box_has_the_three_half_turns_and_its_texture_tells_them_apart() -> None:
    sym = detect_symmetry(model_of(plain(box_mesh())))
    assert sym.kind == "discrete"
    assert len(sym.discrete) == 3
    for e in sym.discrete:
        assert abs(rotation_angle_deg(e.T[:3, :3], np.eye(3)) - 180.0) < 1.0
        axis = Rotation.from_matrix(e.T[:3, :3]).as_rotvec()
        assert np.max(np.abs(axis / np.linalg.norm(axis))) > 0.99  # about a box axis
        assert e.appearance
    textured = detect_symmetry(model_of(box_mesh()))
    assert len(textured.discrete) == 3
    assert not any(e.appearance for e in textured.discrete)


def test_a_cylinder_is_continuous_about_its_axis_and_an_l_shape_has_no_symmetry() -> None:
    sym = detect_symmetry(model_of(plain(cylinder_mesh())))
    assert sym.kind == "continuous"
    (axis, _centre), = sym.continuous_axes
    assert abs(axis @ [0.0, 0.0, 1.0]) > 0.99
    assert detect_symmetry(model_of(plain(l_shape_mesh()))).kind == "none"


def test_the_closest_equivalent_keeps_the_previous_branch_only_where_appearance_allows() -> None:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [20, -35, 60], degrees=True).as_matrix()
    T[:3, 3] = [0.05, -0.02, 0.6]
    sym = detect_symmetry(model_of(plain(box_mesh())))
    flip = sym.discrete[0].T
    previous = T @ flip
    assert np.allclose(closest_equivalent(T, previous, sym), previous)
    textured = detect_symmetry(model_of(box_mesh()))
    assert np.allclose(closest_equivalent(T, T @ textured.discrete[0].T, textured), T)

    can = detect_symmetry(model_of(plain(cylinder_mesh())))
    spun = T.copy()
    spun[:3, :3] = T[:3, :3] @ Rotation.from_rotvec([0.0, 0.0, np.deg2rad(77.0)]).as_matrix()
    assert rotation_angle_deg(closest_equivalent(T, spun, can)[:3, :3], spun[:3, :3]) < 1.5


@pytest.mark.parametrize("seed", [0, 1])
def test_detection_is_invariant_to_where_the_object_frame_is(seed: int) -> None:
    """A completed model's frame is the first camera's, not the box's: the axes are found anyway."""
    pts, cols = plain(box_mesh()).sample_surface(30_000, seed=0)
    R = Rotation.random(random_state=seed).as_matrix()
    sym = detect_symmetry(ObjectModel.from_points(pts @ R.T + [0.1, -0.3, 0.7], cols))
    assert len(sym.discrete) == 3


def box_stage(symmetry: bool) -> TrackingStage:
    """A tracking stage holding a one-colour box model (as mapping would publish it)."""
    pts, _ = plain(box_mesh()).sample_surface(20_000, seed=0)
    n = len(pts)
    arrays = GaussianArrays(pts.astype(np.float32), np.full(n, 0.002, np.float32), np.full((n, 3), 0.7, np.float32),
                            np.full(n, 0.9, np.float32))
    cfg = SessionConfig() if symmetry else SessionConfig(symmetry=None)
    stage = TrackingStage(cfg, 1)
    stage.set_model(ModelRecord(1, 1, arrays, None))
    return stage


def test_a_flipped_symmetric_object_keeps_one_published_pose_over_a_sequence() -> None:
    """Every other frame the tracker sits on the box's 180 deg twin (as a re-registration may land on either)."""
    mesh = plain(box_mesh())
    runs = {}
    for keep in (True, False):
        stage = box_stage(keep)
        flip = stage.symmetry.discrete[0].T if keep else box_stage(True).symmetry.discrete[0].T
        published = []
        for k in range(8):
            T = np.eye(4)
            T[:3, :3] = Rotation.from_euler("xyz", [-120.0, 0.0, 30.0 + 2.0 * k], degrees=True).as_matrix()
            T[:3, 3] = [0.01 * k, 0.0, 0.55]
            r = render_rgbd({1: mesh}, {1: T}, INTR)
            frame = RgbdFrame(k * 33_000_000, "camera", r.color, r.depth, INTR)
            assert stage.tracker is not None
            stage.tracker.reset(T @ flip if k % 2 else T)  # the tracker jumped to the twin on odd frames
            result = stage.track(frame, r.labels == 1).result
            assert result.state == TrackingState.OK
            assert result.T_camera_object is not None
            published.append(result.T_camera_object)
        runs[keep] = [rotation_angle_deg(a[:3, :3], b[:3, :3]) for a, b in itertools.pairwise(published)]
        if keep:
            assert stage.branch_keeps == 4
            assert all(np.linalg.norm(p[:3, 3] - [0.01 * k, 0.0, 0.55]) < 0.005 for k, p in enumerate(published))
    assert max(runs[True]) < 5.0  # about the 2 deg per frame the box turns
    assert min(runs[False]) > 170.0  # without it, the published pose flips every frame


def test_the_benchmark_reports_the_detected_symmetry_beside_the_ground_truth() -> None:
    half_turns = []
    for axis in np.eye(3):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(np.pi * axis).as_matrix()
        half_turns.append(T)
    info = ModelInfo(1, 0.15, np.full(3, -0.06), np.array([0.12, 0.08, 0.05]), tuple(half_turns), ())
    pts, cols = plain(box_mesh()).sample_surface(30_000, seed=0)
    report = symmetry_report(pts, cols, info)
    assert (report.detected, report.detected_count, report.ground_truth, report.ground_truth_count) == \
        ("discrete", 3, "discrete", 3)
    assert report.axis_error_deg < 2.0
    pts, cols = plain(l_shape_mesh()).sample_surface(30_000, seed=0)
    none = symmetry_report(pts, cols, info)
    assert none.detected == "none" and np.isnan(none.axis_error_deg)
