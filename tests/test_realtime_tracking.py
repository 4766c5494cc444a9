"""Tracking that never waits: registration deferred to a background step, a provisional first-view model."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_prior_embedded_shapes import INTR, box_mesh

from unpose_core.gaussians.field import GaussianArrays
from unpose_core.geometry.pointcloud import invert, rotation_angle_deg
from unpose_core.interfaces import RgbdFrame
from unpose_core.pipeline.config import SessionConfig
from unpose_core.pipeline.records import ModelRecord
from unpose_core.pipeline.tracking_stage import TrackingStage
from unpose_core.sim.render import render_rgbd
from unpose_core.tracking import TrackingState

MESH = box_mesh()


def pose(k: int) -> np.ndarray:
    """The box turning 1 deg and moving 2 mm per frame in front of the camera, three sides in view.

    (Seen mostly face-on, point-to-plane ICP against one view's surface slides along the face by the
    prediction's error, 2-9 mm here: the provisional model has no other side to hold it.)
    """
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [-140.0 + k, 25.0, 40.0 + 0.5 * k], degrees=True).as_matrix()
    T[:3, 3] = [0.002 * k, -0.01, 0.55]
    return T


def frame(k: int) -> tuple[RgbdFrame, np.ndarray]:
    r = render_rgbd({1: MESH}, {1: pose(k)}, INTR)
    return RgbdFrame(k * 33_333_333, "camera", r.color, r.depth, INTR), r.labels == 1


def mesh_record(version: int = 1) -> ModelRecord:
    """The box as mapping would publish it (the real model's frame is the mesh's)."""
    pts, cols = MESH.sample_surface(20_000, seed=0)
    n = len(pts)
    arrays = GaussianArrays(pts.astype(np.float32), np.full(n, 0.002, np.float32), (cols / 255.0).astype(np.float32),
                            np.full(n, 0.9, np.float32))
    return ModelRecord(1, version, arrays, np.ones(n, np.float32))


def errors(T: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(translation mm, rotation deg)."""
    return float(np.linalg.norm(T[:3, 3] - T_true[:3, 3]) * 1e3), rotation_angle_deg(T[:3, :3], T_true[:3, :3])


def test_a_deferred_registration_answers_at_once_and_the_relocation_step_finds_the_pose() -> None:
    stage = TrackingStage(SessionConfig(symmetry=None), 1)
    stage.set_model(mesh_record())
    assert stage.tracker is not None
    f, mask = frame(0)
    wrong = pose(0).copy()
    wrong[:3, 3] += [0.1, 0.0, 0.0]
    stage.tracker.reset(wrong)  # 10 cm off, farther than ICP reaches: a global registration is needed
    deferred = stage.track(f, mask, defer_registration=True)
    assert deferred.result.state == TrackingState.RELOCALIZING
    assert deferred.result.reason == "registration deferred"
    assert stage.tracker.registrations == 0 and deferred.candidate is None
    relocated = stage.relocate(f, mask)
    assert relocated.result.state == TrackingState.OK and stage.tracker.registrations == 1
    assert relocated.result.T_camera_object is not None
    t_mm, r_deg = errors(relocated.result.T_camera_object, pose(0))
    assert t_mm < 5.0 and r_deg < 3.0
    f1, mask1 = frame(1)
    nxt = stage.track(f1, mask1, defer_registration=True).result  # tracking goes on from the answer
    assert nxt.state == TrackingState.OK and not nxt.registered


@pytest.mark.parametrize("prior_view", [2, 0], ids=["prior-view-tracked", "prior-view-is-the-first"])
def test_a_provisional_model_tracks_from_the_first_view_and_hands_the_pose_to_the_real_model(prior_view: int) -> None:
    stage = TrackingStage(SessionConfig(symmetry=None), 1)
    f0, m0 = frame(0)
    assert stage.start_provisional(f0, m0)
    assert stage.provisional is not None and stage.version == 0
    tracked = {}
    for k in range(1, 9):
        f, m = frame(k)
        outcome = stage.track(f, m, force_keyframe=True)
        assert outcome.result.state == TrackingState.OK, outcome.result.reason
        assert outcome.candidate is None and outcome.request is None  # nothing is learnt from a provisional model
        assert outcome.result.T_camera_object is not None
        tracked[k] = outcome.result.T_camera_object
    # Against the first view's surface the object frame is the provisional one: the motion must be the true one.
    offsets = [invert(pose(k)) @ tracked[k] for k in tracked]
    for X in offsets:
        t_mm, r_deg = errors(X, offsets[0])
        assert t_mm < 3.0 and r_deg < 2.0
    # The real model's first view (the prior node's frame) fixes its frame: the pose is carried over.
    first_view = (prior_view * 33_333_333, invert(pose(prior_view)))
    assert stage.set_model(mesh_record(), first_view=first_view)
    assert stage.provisional is None and stage.version == 1
    assert stage.tracker is not None and stage.tracker.T_camera_object is not None
    t_mm, r_deg = errors(stage.tracker.T_camera_object, pose(8))
    assert t_mm < 5.0 and r_deg < 3.0
    # The views remembered against the first view's surface are moved into the real model's frame with it.
    assert len(stage.tracker.views) >= 1
    for remembered in stage.tracker.views.views:
        t_mm, r_deg = min((errors(remembered.T_camera_object, pose(k)) for k in tracked), key=lambda e: e[0])
        assert t_mm < 5.0 and r_deg < 3.0
    f9, m9 = frame(9)
    result = stage.track(f9, m9).result
    assert result.state == TrackingState.OK and not result.registered and result.T_camera_object is not None
    t_mm, r_deg = errors(result.T_camera_object, pose(9))
    assert t_mm < 3.0 and r_deg < 2.0


def test_a_provisional_model_is_never_registered_and_without_a_first_view_the_real_model_registers() -> None:
    stage = TrackingStage(SessionConfig(symmetry=None), 1)
    f0, m0 = frame(0)
    assert stage.start_provisional(f0, m0)
    assert stage.tracker is not None
    moved = stage.tracker.T_camera_object.copy()
    moved[:3, 3] += [0.1, 0.0, 0.0]  # 10 cm away: farther than ICP reaches
    stage.tracker.reset(moved)
    lost = stage.track(*frame(1)).result
    assert lost.state == TrackingState.LOST and stage.tracker.registrations == 0
    assert stage.set_model(mesh_record(), first_view=None)
    assert stage.tracker.T_camera_object is None  # no way to carry the pose: the next frame registers
    result = stage.track(*frame(2)).result
    assert result.state == TrackingState.OK and result.registered


def test_a_lost_provisional_model_is_registered_against_its_own_surface_in_the_background() -> None:
    stage = TrackingStage(SessionConfig(symmetry=None), 1)
    f0, m0 = frame(0)
    assert stage.start_provisional(f0, m0)
    assert stage.tracker is not None
    first = stage.tracker.T_camera_object.copy()
    moved = first.copy()
    moved[:3, 3] += [0.1, 0.0, 0.0]  # 10 cm off: farther than ICP reaches (a jump of the camera)
    stage.tracker.reset(moved)
    f1, m1 = frame(1)
    deferred = stage.track(f1, m1, defer_registration=True)
    assert deferred.result.state == TrackingState.RELOCALIZING and stage.tracker.registrations == 0
    relocated = stage.relocate(f1, m1)
    assert relocated.result.state == TrackingState.OK and stage.tracker.registrations == 1
    assert relocated.candidate is None and relocated.request is None  # nothing learnt from it
    assert stage.provisional is not None and stage.version == 0
    # The provisional frame is the first view's: the motion found is frame 0 -> frame 1's
    expected = pose(1) @ np.linalg.inv(pose(0)) @ first
    assert relocated.result.T_camera_object is not None
    t_mm, r_deg = errors(relocated.result.T_camera_object, expected)
    assert t_mm < 5.0 and r_deg < 3.0


@pytest.mark.parametrize("window", [15, 0], ids=["retrack", "retrack-off"])
def test_after_a_brief_loss_tracking_resumes_from_the_last_healthy_pose_without_a_registration(window: int) -> None:
    """A frame whose depth is wrong (a glitch) loses the object; the next good frame tracks again by ICP."""
    from dataclasses import replace  # noqa: PLC0415

    cfg = SessionConfig(symmetry=None)
    stage = TrackingStage(replace(cfg, tracker=replace(cfg.tracker, retrack_frames=window)), 1)
    stage.set_model(mesh_record())
    assert stage.tracker is not None
    stage.tracker.reset(pose(0))
    for k in range(3):
        assert stage.track(*frame(k), defer_registration=True).result.state == TrackingState.OK
    f, mask = frame(3)
    glitch = RgbdFrame(f.stamp_ns, f.frame_id, f.color, np.where(mask, f.depth + 0.08, f.depth), INTR)
    assert stage.track(glitch, mask, defer_registration=True).result.state == TrackingState.RELOCALIZING
    stage.tracker.state = TrackingState.LOST  # as a background registration of the glitch leaves it
    after = stage.track(*frame(4), defer_registration=True).result
    if window == 0:
        assert after.state == TrackingState.RELOCALIZING  # waits for a global registration
        return
    assert after.state == TrackingState.OK and not after.registered and stage.tracker.registrations == 0
    assert after.T_camera_object is not None
    t_mm, r_deg = errors(after.T_camera_object, pose(4))
    assert t_mm < 5.0 and r_deg < 3.0


@pytest.mark.parametrize("offset_m", [0.04, 0.06])
@pytest.mark.parametrize("second_chance", [True, False], ids=["second-chance", "frame-icp-only"])
def test_a_failed_frame_check_gets_a_second_chance_from_registrations_longer_icp(offset_m: float,
                                                                                  second_chance: bool) -> None:
    """A prediction 4-6 cm off: the frame ICP falls short, the longer ICP from the same start lands, no registration."""
    from dataclasses import replace  # noqa: PLC0415

    cfg = SessionConfig(symmetry=None)
    stage = TrackingStage(replace(cfg, tracker=replace(cfg.tracker, second_chance_icp=second_chance)), 1)
    stage.set_model(mesh_record())
    assert stage.tracker is not None
    off = pose(0).copy()
    off[:3, 3] += [offset_m, 0.0, 0.0]
    stage.tracker.reset(off)
    result = stage.track(*frame(0), defer_registration=True).result
    assert stage.tracker.registrations == 0 and not result.registered
    if not second_chance:
        assert result.state == TrackingState.RELOCALIZING  # a background registration would be next
        return
    assert result.state == TrackingState.OK and result.T_camera_object is not None
    t_mm, r_deg = errors(result.T_camera_object, pose(0))
    assert t_mm < 2.0 and r_deg < 1.0
