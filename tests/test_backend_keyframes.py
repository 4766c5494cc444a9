"""Backend keyframe policy: closest keyframe by viewing direction, inlier-fraction threshold."""

from __future__ import annotations

import numpy as np
import pytest

from unpose_core.backend import BackendConfig, BackendError, KeyframeDatabase, View
from unpose_core.backend.synthetic import camera_pose, render_real, textured_box, virtual_views


@pytest.fixture(scope="module")
def mesh():
    return textured_box(seed=2)


def test_keyframe_decision_follows_the_match_fraction_to_the_closest_keyframe(mesh) -> None:
    db = KeyframeDatabase()
    first = db.should_add(View.from_keyframe(render_real(mesh, camera_pose(0.0, 30.0, 0.4))), np.eye(4))
    assert first.add
    assert first.closest_id is None
    a = db.add(render_real(mesh, camera_pose(0.0, 30.0, 0.4)))
    b = db.add(render_real(mesh, camera_pose(90.0, 30.0, 0.4)))
    near = render_real(mesh, camera_pose(3.0, 31.0, 0.41))
    d = db.should_add(View.from_keyframe(near), near.T_object_camera)
    assert not d.add, d.reason
    assert d.closest_id == a
    assert d.matches is not None
    assert d.matches.inlier_fraction > 1 / 3
    far = render_real(mesh, camera_pose(40.0, 30.0, 0.4))
    d = db.should_add(View.from_keyframe(far), far.T_object_camera)
    assert d.add, d.reason
    assert d.closest_id == a  # 40 deg from a, 50 deg from b
    assert d.view_angle_deg == pytest.approx(40.0 * np.cos(np.deg2rad(30.0)), abs=3.0)
    # the pose estimate picks the keyframe: the same frame "seen" at b's pose is matched against b
    d = db.should_add(View.from_keyframe(far), db[b].T_object_camera)
    assert d.closest_id == b


def test_prior_views_count_as_keyframes_and_the_decision_makes_the_edge(mesh) -> None:
    backend = BackendConfig().setup()
    prior = backend.add_virtual_keyframes(virtual_views(mesh))
    frame = render_real(mesh, camera_pose(2.0, 8.0, 0.4))
    d = backend.should_add(View.from_keyframe(frame), frame.T_object_camera)
    assert d.closest_id == prior[0]  # the azimuth-0 prior view
    update = backend.add_keyframe(frame, d)
    assert update.keyframe_id == max(prior) + 1
    assert any(e.j == prior[0] for e in update.edges)
    assert update.keyframe_id in backend.graph.fixed  # first real keyframe anchors the object frame
    with pytest.raises(BackendError, match="already"):
        backend.db.add(frame, update.keyframe_id)
    with pytest.raises(BackendError, match="virtual"):
        backend.add_keyframe(virtual_views(mesh)[0])
