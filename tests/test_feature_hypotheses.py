"""Per-frame registration with feature hypotheses: keyframe matches find poses the icosphere set misses."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from unpose_core.backend.synthetic import orbit_keyframes, render_real, textured_box
from unpose_core.geometry.pointcloud import rotation_angle_deg
from unpose_core.interfaces import RgbdFrame
from unpose_core.session import SessionConfig
from unpose_core.tracking.registration import RegistrationConfig

pytestmark = pytest.mark.usefixtures("single_torch_thread")

MESH = textured_box(seed=5)


def _frame(T_object_camera: np.ndarray) -> tuple[RgbdFrame, np.ndarray]:
    kf = render_real(MESH, T_object_camera)
    return RgbdFrame(0, "camera", kf.color, kf.depth, kf.intrinsics), kf.mask


def _rolled(T_object_camera: np.ndarray, deg: float) -> np.ndarray:
    """The same camera turned about its optical axis."""
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    R = np.eye(4)
    R[:2, :2] = [[c, -s], [s, c]]
    return T_object_camera @ R


def _errors(T: np.ndarray | None, T_true: np.ndarray) -> tuple[float, float]:
    assert T is not None
    return float(np.linalg.norm(T[:3, 3] - T_true[:3, 3])) * 1e3, rotation_angle_deg(T[:3, :3], T_true[:3, :3])


def test_feature_hypotheses_find_the_poses_a_coarse_icosphere_misses() -> None:
    # 12 viewpoints, one in-plane rotation: the camera rolled about its axis lies between the hypotheses,
    # and the box's shape alone fits it turned 90 or 180 deg. Its texture matches the first keyframe.
    coarse = RegistrationConfig(icosphere_subdivisions=0, in_plane=1)
    cfg = SessionConfig(init_iterations=20, keyframe_iterations=8, feature_hypotheses=True)
    session = replace(cfg, tracker=replace(cfg.tracker, registration=coarse)).setup()
    T0 = orbit_keyframes(MESH, 4, elevation_deg=(35.0, 35.0))[0].T_object_camera
    frame, mask = _frame(T0)
    assert session.initialize(frame, mask, T0).ok
    missed = 0
    for deg in (60.0, 120.0, 250.0):
        T_oc = _rolled(T0, deg)
        T_true = np.linalg.inv(T_oc)
        frame, mask = _frame(T_oc)
        icosphere_only = session.tracking.register(frame, mask)  # what register() does without the features
        missed += _errors(icosphere_only.T_camera_object, T_true)[1] > 30.0
        dt, dr = _errors(session.register(frame, mask).T_camera_object, T_true)
        assert dt < 3.0
        assert dr < 2.0
    assert missed >= 2
