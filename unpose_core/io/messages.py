"""Decode ROS message objects into unpose_core records, and build rosbags messages for bag writing.

Decoders are duck-typed: they read only field names, which rclpy messages and rosbags messages share,
so nodes and bag tools decode the same way. Builders make rosbags message objects (for bags written
without ROS); the rclpy builders live in ``unpose_ros.conversions``.
"""

from __future__ import annotations

import math
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from unpose_core.interfaces import CameraIntrinsics, Float32Array, FloatArray, UInt8Array, UInt16Array
from unpose_core.io import image_codec
from unpose_core.io.camera_check import CameraInfoError, check_intrinsics


class StampLike(Protocol):
    """builtin_interfaces/Time, or anything with its two fields."""

    sec: int
    nanosec: int


def stamp_to_ns(stamp: StampLike) -> int:
    """builtin_interfaces/Time as integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_sec_nanosec(stamp_ns: int) -> tuple[int, int]:
    """Integer nanoseconds as (sec, nanosec) of builtin_interfaces/Time."""
    return stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000


def decode_image(msg: Any) -> tuple[npt.NDArray[np.generic], str]:  # noqa: ANN401
    """Pixels and encoding of a sensor_msgs/Image or CompressedImage."""
    if hasattr(msg, "format"):
        return image_codec.decode_compressed(msg.format, msg.data)
    pixels = image_codec.decode_raw(msg.encoding, msg.height, msg.width, msg.step,
                                    bool(msg.is_bigendian), msg.data)
    return pixels, msg.encoding


def rgb_from_msg(msg: Any) -> UInt8Array:  # noqa: ANN401
    """Colour image message as HxWx3 uint8 RGB."""
    return image_codec.to_rgb(*decode_image(msg))


def depth_from_msg(msg: Any) -> Float32Array:  # noqa: ANN401
    """Depth image message as float32 metres (0 = no measurement)."""
    return image_codec.to_depth_metres(*decode_image(msg))


def labels_from_msg(msg: Any) -> UInt16Array:  # noqa: ANN401
    """Instance-label image message as uint16 labels."""
    return image_codec.to_labels(*decode_image(msg))


def intrinsics_from_camera_info(msg: Any) -> CameraIntrinsics:  # noqa: ANN401
    """sensor_msgs/CameraInfo as CameraIntrinsics (distortion model and coefficients kept).

    Raises CameraInfoError (an ImageError) when K is not a 9-vector or the intrinsics are implausible
    (``unpose_core.io.camera_check.check_intrinsics``: NaN, inf, a focal length of 1e-9 px).
    """
    k = np.asarray(msg.k, dtype=np.float64)
    if k.shape != (9,):
        msg_ = f"camera_info has no valid intrinsics (k={k.tolist()}, size {msg.width}x{msg.height})"
        raise CameraInfoError(msg_)
    return check_intrinsics(CameraIntrinsics.from_K(k, int(msg.width), int(msg.height),
                                                    distortion_model=str(msg.distortion_model),
                                                    distortion=tuple(float(x) for x in msg.d)))


def pose_to_matrix(position: Any, orientation: Any) -> FloatArray:  # noqa: ANN401
    """Point (x, y, z) + quaternion (x, y, z, w) as a 4x4 transform."""
    x, y, z, w = float(orientation.x), float(orientation.y), float(orientation.z), float(orientation.w)
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if not abs(norm - 1.0) <= 1e-3:  # also NaN
        msg = f"quaternion {[x, y, z, w]} is not unit length"
        raise ValueError(msg)
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    # Closed form, not scipy's Rotation: a node converts a dozen poses per object and frame (issue 17).
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w), float(position.x)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w), float(position.y)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y), float(position.z)],
        [0.0, 0.0, 0.0, 1.0]])


def matrix_to_pose(T: npt.ArrayLike) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
    """4x4 rigid transform as ((x, y, z), (qx, qy, qz, qw)) with qw >= 0.

    A rotation part that is not orthonormal (to 1e-6) is replaced by its nearest rotation (scipy).
    """
    M = np.asarray(T, dtype=np.float64)
    R = M[:3, :3]
    if float(np.abs(R @ R.T - np.eye(3)).max()) > 1e-6 or np.linalg.det(R) < 0:
        from scipy.spatial.transform import Rotation  # noqa: PLC0415

        qx, qy, qz, qw = (float(v) for v in Rotation.from_matrix(R).as_quat())
    else:
        qx, qy, qz, qw = _quaternion_of_rotation(R.tolist())
    if qw < 0:
        qx, qy, qz, qw = -qx, -qy, -qz, -qw
    return (float(M[0, 3]), float(M[1, 3]), float(M[2, 3])), (qx, qy, qz, qw)


def _quaternion_of_rotation(m: list[list[float]]) -> tuple[float, float, float, float]:
    """(x, y, z, w) of an orthonormal 3x3 (Shepperd: divide by the largest of the four terms)."""
    trace = m[0][0] + m[1][1] + m[2][2]
    if trace > 0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q = ((m[2][1] - m[1][2]) / s, (m[0][2] - m[2][0]) / s, (m[1][0] - m[0][1]) / s, 0.25 * s)
    elif m[0][0] > m[1][1] and m[0][0] > m[2][2]:
        s = 2.0 * math.sqrt(1.0 + m[0][0] - m[1][1] - m[2][2])
        q = (0.25 * s, (m[0][1] + m[1][0]) / s, (m[0][2] + m[2][0]) / s, (m[2][1] - m[1][2]) / s)
    elif m[1][1] > m[2][2]:
        s = 2.0 * math.sqrt(1.0 + m[1][1] - m[0][0] - m[2][2])
        q = ((m[0][1] + m[1][0]) / s, 0.25 * s, (m[1][2] + m[2][1]) / s, (m[0][2] - m[2][0]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m[2][2] - m[0][0] - m[1][1])
        q = ((m[0][2] + m[2][0]) / s, (m[1][2] + m[2][1]) / s, 0.25 * s, (m[1][0] - m[0][1]) / s)
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return q[0] / n, q[1] / n, q[2] / n, q[3] / n
