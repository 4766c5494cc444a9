"""Backend matching: SIFT features on the object, 3D lifting, verified relative transforms."""

from __future__ import annotations

import numpy as np
import pytest

from unpose_core.backend import BackendError, SiftMatcher, View, correspond
from unpose_core.backend.rigid import kabsch, pose_error, ransac_rigid
from unpose_core.backend.synthetic import camera_pose, render_real, render_virtual, textured_box
from unpose_core.errors import UnposeError
from unpose_core.geometry.pointcloud import transform


@pytest.fixture(scope="module")
def mesh():
    return textured_box(seed=3)


@pytest.fixture(scope="module")
def matcher():
    return SiftMatcher()


def test_kabsch_and_ransac_recover_a_transform_among_outliers() -> None:
    rng = np.random.default_rng(0)
    T = camera_pose(40.0, 20.0, 0.5)
    src = rng.uniform(-0.1, 0.1, (200, 3))
    dst = transform(T, src)
    assert np.allclose(kabsch(src, dst), T, atol=1e-9)
    dst_noisy = dst + rng.normal(0, 5e-4, dst.shape)
    dst_noisy[:80] = rng.uniform(-0.5, 0.5, (80, 3))  # 40 % outliers
    res = ransac_rigid(src, dst_noisy, 0.005, seed=1)
    assert res.inliers[80:].mean() > 0.95
    assert res.inliers[:80].mean() < 0.05
    dt, dr = pose_error(res.T_dst_src, T)
    assert dt < 1e-3
    assert dr < 0.2


def test_matching_recovers_the_relative_transform_of_two_real_views(mesh, matcher) -> None:
    a = render_real(mesh, camera_pose(20.0, 30.0, 0.40))
    b = render_real(mesh, camera_pose(32.0, 38.0, 0.45))
    fa, fb = matcher.extract(View.from_keyframe(a)), matcher.extract(View.from_keyframe(b))
    assert len(fa) > 200
    # every feature lies on the object and its 3D point is the object's surface seen by that camera
    px = np.rint(fa.uv).astype(int)
    assert a.mask[px[:, 1], px[:, 0]].all()
    c = correspond(fa, fb, matcher)
    assert c.ok
    assert c.num_inliers > 100
    assert ((c.q >= 0) & (c.q <= 1)).all()
    assert np.allclose(c.certainty_a, 1.0)
    T_gt = np.linalg.inv(a.T_object_camera) @ b.T_object_camera  # X_a = T_a_b X_b
    dt, dr = pose_error(c.T_a_b, T_gt)
    assert dt < 3e-3
    assert dr < 0.5
    # inlier 3D points agree in the object frame to about a millimetre
    Xa = transform(a.T_object_camera, c.X_a[c.inliers])
    Xb = transform(b.T_object_camera, c.X_b[c.inliers])
    assert np.median(np.linalg.norm(Xa - Xb, axis=1)) < 2e-3
    s = c.swapped()
    assert np.allclose(s.T_a_b @ c.T_a_b, np.eye(4), atol=1e-9)


def test_matching_a_real_view_to_an_orthographic_prior_view(mesh, matcher) -> None:
    real = render_real(mesh, camera_pose(5.0, 15.0, 0.40))
    cert = np.full((256, 256), 0.5, np.float32)
    virt = render_virtual(mesh, camera_pose(0.0, 0.0, 0.40), certainty=cert)
    c = correspond(matcher.extract(View.from_keyframe(real)), matcher.extract(View.from_keyframe(virt)), matcher)
    assert c.ok
    assert np.allclose(c.certainty_b, 0.5)
    dt, dr = pose_error(c.T_a_b, np.linalg.inv(real.T_object_camera) @ virt.T_object_camera)
    assert dt < 5e-3
    assert dr < 1.0


def test_views_of_different_objects_do_not_verify(mesh, matcher) -> None:
    other = textured_box(seed=77)
    a = render_real(mesh, camera_pose(20.0, 30.0, 0.40))
    b = render_real(other, camera_pose(20.0, 30.0, 0.40))
    c = correspond(matcher.extract(View.from_keyframe(a)), matcher.extract(View.from_keyframe(b)), matcher)
    assert not c.ok


def test_bad_views_raise_clear_errors(mesh) -> None:
    kf = render_real(mesh, camera_pose(0.0, 30.0, 0.4))
    with pytest.raises(BackendError, match="mask is empty"):
        View.from_images(kf.color, kf.depth, np.zeros_like(kf.mask), kf.intrinsics)
    with pytest.raises(BackendError, match="no valid depth"):
        View.from_images(kf.color, np.zeros_like(kf.depth), kf.mask, kf.intrinsics)
    with pytest.raises(UnposeError, match="disagree"):
        View.from_images(kf.color[:10], kf.depth, kf.mask, kf.intrinsics)
