"""Back-projection of depth into points and rigid transforms of point sets."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from unpose_core.interfaces import CameraIntrinsics, Float32Array, FloatArray, UInt8Array


def backproject(depth: Float32Array, intr: CameraIntrinsics, mask: npt.NDArray[np.generic] | None = None,
                color: UInt8Array | None = None) -> tuple[FloatArray, UInt8Array | None]:
    """Camera-frame points (N, 3) of the valid (depth > 0) pixels inside ``mask``, and their colours."""
    valid = depth > 0
    if mask is not None:
        valid &= mask.astype(bool)
    v, u = np.nonzero(valid)
    return backproject_pixels(depth, intr, v, u), (None if color is None else color[v, u])


def backproject_pixels(depth: Float32Array, intr: CameraIntrinsics, v: npt.NDArray[np.integer],
                       u: npt.NDArray[np.integer]) -> FloatArray:
    """Camera-frame points (N, 3) of pixels (row ``v``, column ``u``); their depth must be valid."""
    return pixels_to_points(u, v, depth[v, u], intr)


def pixels_to_points(u: npt.NDArray[np.integer], v: npt.NDArray[np.integer], z: npt.NDArray[np.floating],
                     intr: CameraIntrinsics) -> FloatArray:
    """Camera-frame points (N, 3) of pixels (column ``u``, row ``v``) at depths ``z`` (metres)."""
    z = np.asarray(z, np.float64)
    return np.stack([(u - intr.cx) * z / intr.fx, (v - intr.cy) * z / intr.fy, z], axis=1)


def transform(T: npt.ArrayLike, points: FloatArray) -> FloatArray:
    """``T @ p`` for (N, 3) points."""
    M = np.asarray(T, dtype=np.float64)
    return points @ M[:3, :3].T + M[:3, 3]


def invert(T: npt.ArrayLike) -> FloatArray:
    """``T_BA`` of a 4x4 ``T_AB`` (float64)."""
    return np.linalg.inv(np.asarray(T, dtype=np.float64)).astype(np.float64, copy=False)


def project(points_camera: FloatArray, intr: CameraIntrinsics) -> FloatArray:
    """Pixel coordinates (N, 2) of camera-frame points (z > 0 assumed)."""
    z = points_camera[:, 2]
    return np.stack([points_camera[:, 0] * intr.fx / z + intr.cx, points_camera[:, 1] * intr.fy / z + intr.cy], 1)


def rotation_angle_deg(R_a: FloatArray, R_b: FloatArray) -> float:
    """Angle of the rotation between two rotation matrices, degrees."""
    cos = (np.trace(R_a.T @ R_b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def rotation_angles_deg(R_a: FloatArray, R_b: FloatArray) -> FloatArray:
    """(N, K) angles of the rotations between (N, 3, 3) ``R_a`` and (K, 3, 3) ``R_b``, degrees."""
    cos = (np.einsum("nji,kji->nk", np.asarray(R_a, np.float64), np.asarray(R_b, np.float64)) - 1.0) / 2.0
    deg: FloatArray = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return deg


def pixels_in_view(points_object: FloatArray, T_object_camera: npt.ArrayLike, intr: CameraIntrinsics,
                   near: float = 1e-3) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], FloatArray,
                                                npt.NDArray[np.bool_]]:
    """Nearest pixel (u, v), camera depth z and an inside-the-image mask of object-frame points."""
    X = transform(np.linalg.inv(np.asarray(T_object_camera, dtype=np.float64)), points_object)
    z = X[:, 2]
    ok = z > near
    u = np.full(len(z), -1, dtype=np.int64)
    v = np.full(len(z), -1, dtype=np.int64)
    uv = project(X[ok], intr)
    u[ok], v[ok] = np.rint(uv[:, 0]).astype(np.int64), np.rint(uv[:, 1]).astype(np.int64)
    ok &= (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
    return u, v, z, ok
