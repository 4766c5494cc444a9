"""The object session: first view -> prior -> field -> tracking, new keyframes, save and resume."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_prior_embedded_shapes import INTR, box_mesh, render_scene

from unpose_core.geometry.pointcloud import rotation_angle_deg
from unpose_core.interfaces import RgbdFrame
from unpose_core.session import ObjectSession, SessionConfig
from unpose_core.tracking import TrackingState

pytestmark = pytest.mark.usefixtures("single_torch_thread")


def frame_at(azimuth_deg: float, elevation_deg: float = 35.0, distance: float = 0.45) -> tuple[RgbdFrame, np.ndarray, np.ndarray]:
    a, e = np.radians(azimuth_deg), np.radians(elevation_deg)
    eye = distance * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    scene = render_scene(box_mesh(0.12, 0.08, 0.05), tuple(eye))
    inp = scene.inp
    return RgbdFrame(0, "camera", inp.color, inp.depth, INTR), inp.mask, scene.T_camera_object


@pytest.fixture(scope="module")
def session() -> ObjectSession:
    s = SessionConfig(init_iterations=20, keyframe_iterations=8, keyframe_min_angle_deg=25.0).setup()
    frame, mask, T = frame_at(0.0)
    report = s.initialize(frame, mask, np.linalg.inv(T))  # object frame = the mesh's
    assert report.ok, report.reason
    assert report.num_virtual == 6
    assert np.allclose(report.T_camera_object, T)
    return s


def test_session_tracks_views_around_the_object_and_adds_keyframes(session: ObjectSession) -> None:
    errors = []
    for az in range(8, 57, 8):
        frame, mask, T = frame_at(float(az))
        r = session.track(frame, mask)
        assert r.state == TrackingState.OK, r.reason
        assert r.T_camera_object is not None
        errors.append((np.linalg.norm(r.T_camera_object[:3, 3] - T[:3, 3]) * 1e3,
                       rotation_angle_deg(r.T_camera_object[:3, :3], T[:3, :3])))
    assert max(e[0] for e in errors) < 8.0
    assert max(e[1] for e in errors) < 6.0
    assert len(session.real_keyframes) >= 2  # 56 deg around: at least one new side was added
    assert session.version >= 2


def test_session_saves_and_resumes(session: ObjectSession, tmp_path: Path) -> None:
    session.save(tmp_path / "obj1")
    resumed = ObjectSession.load(tmp_path / "obj1")
    assert resumed.field.num == session.field.num
    assert len(resumed.real_keyframes) == len(session.real_keyframes)  # keyframe images restored too
    assert resumed.tracker is not None and session.tracker is not None
    assert np.allclose(resumed.tracker.T_camera_object, session.tracker.T_camera_object)
    frame, mask, T = frame_at(60.0)
    r = resumed.track(frame, mask, add_keyframes=False)
    assert r.state == TrackingState.OK
    assert np.linalg.norm(r.T_camera_object[:3, 3] - T[:3, 3]) < 0.01


def test_unusable_first_views_are_reported_not_raised() -> None:
    s = SessionConfig(prior="none").setup()
    frame, mask, _ = frame_at(0.0)
    report = s.initialize(frame, np.zeros_like(mask))
    assert not report.ok
    assert "masked pixels" in report.reason
    assert not s.initialized
    with pytest.raises(Exception, match="initialize"):
        s.track(frame, mask)


def test_session_without_prior_starts_from_the_observation() -> None:
    s = SessionConfig(prior="none", init_iterations=10).setup()
    frame, mask, _ = frame_at(0.0)
    report = s.initialize(frame, mask)
    assert report.ok
    assert report.num_virtual == 0
    # Default object frame: the first camera's axes at the object's centre.
    assert np.allclose(report.T_camera_object[:3, :3], np.eye(3))


def test_views_are_placed_from_drifting_odometry() -> None:
    """Setting "estimated" as the benchmark runs it: odometry that drifted 6 deg and 4 cm after the first view.

    ICP from the drifted guess is not healthy; the guided fit (the guess's rotation as a prior, the position
    from the cloud) places both later views, and the verification accepts them.
    """
    s = SessionConfig(init_iterations=20, keyframe_iterations=8).setup()
    views = [frame_at(az) for az in (0.0, 25.0, 50.0)]
    frames = [replace(f, stamp_ns=k * 1_000_000_000) for k, (f, _, _) in enumerate(views)]
    T0 = views[0][2]
    report = s.initialize(frames[0], views[0][1], np.linalg.inv(T0))
    assert report.ok, report.reason
    drift = np.eye(4)
    drift[:3, :3] = Rotation.from_rotvec(np.deg2rad(6.0) * np.array([0.6, 0.8, 0.0])).as_matrix()
    drift[:3, 3] = [0.03, -0.02, 0.01]
    odometry = [T0 @ np.linalg.inv(T) @ (np.eye(4) if k == 0 else drift) for k, (_, _, T) in enumerate(views)]
    s.tracking.anchor_world(np.eye(4))  # the odometry's world is the first camera
    for k in (1, 2):
        T = views[k][2]
        guess = s.tracking.world_guess(odometry[k])
        assert guess is not None and np.linalg.norm(guess[:3, 3] - T[:3, 3]) > 0.03
        outcome = s.track_outcome(frames[k], views[k][1], T_world_camera=odometry[k], force_keyframe=True)
        assert outcome.verdict is not None and outcome.verdict.accepted, outcome.verdict
        assert not outcome.result.registered
        assert np.linalg.norm(outcome.result.T_camera_object[:3, 3] - T[:3, 3]) < 0.01
        assert rotation_angle_deg(outcome.result.T_camera_object[:3, :3], T[:3, :3]) < 6.0
