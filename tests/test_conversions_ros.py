"""rclpy messages <-> numpy/records round-trip (images, camera info, poses, point clouds)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation
from test_image_codec import images

from unpose_core.interfaces import CameraIntrinsics
from unpose_core.io.errors import ImageError
from unpose_ros import conversions as cv


@given(images(), st.integers(0, 2**62))
@settings(max_examples=150, deadline=None)
def test_image_msg_roundtrip_every_encoding_padded_and_big_endian(case: tuple, stamp_ns: int) -> None:
    pixels, encoding, step, big = case
    msg = cv.image_msg(pixels, encoding, stamp_ns, "cam", step=step, is_bigendian=big)
    assert msg.step == step
    assert msg.is_bigendian == int(big)
    assert cv.stamp_to_ns(msg.header.stamp) == stamp_ns
    np.testing.assert_array_equal(cv.image_to_array(msg), pixels)


def test_typed_decoders_apply_the_project_conventions() -> None:
    bgr = np.zeros((2, 3, 3), np.uint8)
    bgr[..., 2] = 255
    assert cv.rgb_from_msg(cv.image_msg(bgr, "bgr8"))[0, 0].tolist() == [255, 0, 0]
    mm = np.full((2, 3), 1500, np.uint16)
    np.testing.assert_allclose(cv.depth_from_msg(cv.image_msg(mm, "16UC1")), 1.5)
    labels = np.array([[0, 3], [3, 7]], np.uint8)
    assert cv.labels_from_msg(cv.image_msg(labels, "mono8")).dtype == np.uint16


def test_compressed_messages_decode_like_raw_ones() -> None:
    depth = np.array([[0, 700, 1200]], np.uint16)
    np.testing.assert_allclose(cv.depth_from_msg(cv.compressed_depth_msg(depth, "16UC1")), [[0, 0.7, 1.2]],
                               rtol=1e-6)
    rgb = np.full((4, 4, 3), 128, np.uint8)
    np.testing.assert_array_equal(cv.rgb_from_msg(cv.compressed_image_msg(rgb, "rgb8", "png")), rgb)


def test_wrong_size_image_message_is_a_clear_error() -> None:
    msg = cv.image_msg(np.zeros((4, 4), np.uint16), "16UC1")
    msg.height = 5
    with pytest.raises(ImageError, match="expected height\\*step"):
        cv.depth_from_msg(msg)


def test_camera_info_roundtrip_keeps_distortion_model() -> None:
    intr = CameraIntrinsics(640, 480, 615.2, 615.9, 321.5, 240.25, "plumb_bob", (0.1, -0.2, 0.001, 0.002, 0.03))
    msg = cv.camera_info_from_intrinsics(intr, 5, "camera_color_optical_frame")
    assert cv.intrinsics_from_camera_info(msg) == intr
    assert list(msg.p)[:3] == [615.2, 0.0, 321.5]


def test_camera_info_without_intrinsics_is_rejected() -> None:
    msg = cv.camera_info_from_intrinsics(CameraIntrinsics(640, 480, 1, 1, 0, 0))
    msg.k = [0.0] * 9
    with pytest.raises(ImageError, match="no valid intrinsics"):
        cv.intrinsics_from_camera_info(msg)


@given(st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1),
       st.lists(st.floats(-5, 5), min_size=3, max_size=3))
@settings(max_examples=100, deadline=None)
def test_pose_and_transform_roundtrip_4x4(quat: list[float], t: list[float]) -> None:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(quat).as_matrix()
    T[:3, 3] = t
    np.testing.assert_allclose(cv.matrix_from_pose(cv.pose_from_matrix(T)), T, atol=1e-9)
    np.testing.assert_allclose(cv.matrix_from_pose_stamped(cv.pose_stamped_from_matrix(T, 1, "cam")), T, atol=1e-9)
    ts = cv.transform_stamped_from_matrix(T, 2, "cam", "unpose/object_1")
    assert (ts.header.frame_id, ts.child_frame_id) == ("cam", "unpose/object_1")
    np.testing.assert_allclose(cv.matrix_from_transform(ts), T, atol=1e-9)


@given(st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1))
@settings(max_examples=200, deadline=None)
def test_closed_form_quaternions_match_scipy(quat: list[float]) -> None:
    """The nodes' closed-form conversions give scipy's quaternion (qw >= 0) and rotation matrix."""
    from unpose_core.io.messages import matrix_to_pose  # noqa: PLC0415

    R = Rotation.from_quat(quat)
    T = np.eye(4)
    T[:3, :3] = R.as_matrix()
    expected = R.as_quat() * (1 if R.as_quat()[3] >= 0 else -1)
    q = np.array(matrix_to_pose(T)[1])
    assert np.allclose(q, expected, atol=1e-12) or (abs(q[3]) < 1e-9 and np.allclose(q, -expected, atol=1e-12))
    np.testing.assert_allclose(cv.matrix_from_pose(cv.pose_from_matrix(T))[:3, :3], R.as_matrix(), atol=1e-12)


@pytest.mark.parametrize("R", [np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0]),
                               np.eye(3) + 1e-4 * np.arange(9).reshape(3, 3)], ids=["x180", "y180", "z180", "skewed"])
def test_half_turns_and_a_non_orthonormal_rotation_convert_to_the_nearest_rotation(R: np.ndarray) -> None:
    T = np.eye(4)
    T[:3, :3] = R
    nearest = Rotation.from_matrix(R).as_matrix()
    np.testing.assert_allclose(cv.matrix_from_pose(cv.pose_from_matrix(T))[:3, :3], nearest, atol=1e-9)


def test_point_cloud2_carries_xyz_rgb_and_extra_fields() -> None:
    rng = np.random.default_rng(1)
    xyz = rng.normal(size=(50, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, (50, 3), dtype=np.uint8)
    radius = rng.uniform(0.001, 0.01, 50).astype(np.float32)
    msg = cv.point_cloud2(xyz, 7, "unpose/object_1", rgb=rgb, fields={"radius": radius})
    assert [f.name for f in msg.fields] == ["x", "y", "z", "rgb", "radius"]
    assert msg.width == 50
    assert msg.point_step == 20
    assert len(msg.data) == 1000
    back = cv.point_cloud2_to_arrays(msg)
    np.testing.assert_array_equal(np.stack([back["x"], back["y"], back["z"]], 1), xyz)
    np.testing.assert_array_equal(back["rgb"], rgb)
    np.testing.assert_array_equal(back["radius"], radius)
    with pytest.raises(ValueError, match="rgb has 3 rows for 50 points"):
        cv.point_cloud2(xyz, 0, "f", rgb=rgb[:3])


def test_symmetry_message_roundtrip() -> None:
    from unpose_core.tracking.symmetry import Symmetry, SymmetryElement  # noqa: PLC0415
    from unpose_ros.nodes import messages  # noqa: PLC0415

    flip = np.eye(4)
    flip[:3, :3] = Rotation.from_rotvec([np.pi, 0.0, 0.0]).as_matrix()
    flip[:3, 3] = [0.0, 0.02, -0.01]
    sym = Symmetry((SymmetryElement(flip, 0.97, False),), ((np.array([0.0, 0.0, 1.0]), np.array([0.01, 0.0, 0.0])),),
                   (True,))
    msg = messages.symmetry_msg(7, 3, sym)
    assert (msg.object_id, msg.model_version, msg.kind) == (7, 3, "continuous")
    back = messages.symmetry_from_msg(msg)
    assert np.allclose(back.discrete[0].T, flip) and not back.discrete[0].appearance
    assert np.allclose(back.continuous_axes[0][0], [0, 0, 1]) and np.allclose(back.continuous_axes[0][1], [0.01, 0, 0])
    assert back.continuous_appearance == (True,)
