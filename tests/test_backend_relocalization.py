"""Backend relocalization: pose of held-out views from the keyframe database, no pose prior."""

from __future__ import annotations

import numpy as np
import pytest

from unpose_core.backend import BackendConfig, View
from unpose_core.backend.rigid import pose_error
from unpose_core.backend.synthetic import orbit_keyframes, random_view_pose, render_real, textured_box


@pytest.fixture(scope="module")
def setup():
    mesh = textured_box(seed=5)
    backend = BackendConfig().setup()
    kfs = orbit_keyframes(mesh, 8, elevation_deg=(20.0, 20.0)) + orbit_keyframes(
        mesh, 8, elevation_deg=(55.0, 55.0), start_azimuth_deg=22.5)
    for kf in kfs:
        backend.add_keyframe(kf, detect_loops=False)
    return mesh, backend


def test_relocalization_recovers_held_out_views(setup) -> None:
    mesh, backend = setup
    rng = np.random.default_rng(11)
    for _ in range(3):
        query = render_real(mesh, random_view_pose(rng))
        result = backend.relocalize(View.from_keyframe(query))
        assert result is not None
        dt, dr = pose_error(result.T_object_camera, query.T_object_camera)
        assert dt < 0.01
        assert dr < 2.0
        assert np.allclose(result.T_camera_object @ result.T_object_camera, np.eye(4), atol=1e-9)
        assert result.num_inliers >= backend.config.relocalization.min_inliers
        assert result.best_keyframe_id in result.keyframe_ids


def test_relocalization_rejects_another_object(setup) -> None:
    _, backend = setup
    other = textured_box((0.1, 0.1, 0.08), seed=99)
    rng = np.random.default_rng(12)
    for _ in range(2):
        assert backend.relocalize(View.from_keyframe(render_real(other, random_view_pose(rng)))) is None
