"""Build rosbags message objects (sensor_msgs, geometry_msgs, unpose_msgs) for writing bags without ROS."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from unpose_core.io import image_codec
from unpose_core.io.bags import typestore
from unpose_core.io.messages import matrix_to_pose, ns_to_sec_nanosec

if TYPE_CHECKING:
    from unpose_core.interfaces import CameraIntrinsics


def _t(name: str) -> Any:  # noqa: ANN401
    return typestore().types[name]


def header(stamp_ns: int, frame_id: str) -> Any:  # noqa: ANN401
    """std_msgs/Header."""
    sec, nanosec = ns_to_sec_nanosec(stamp_ns)
    return _t("std_msgs/msg/Header")(stamp=_t("builtin_interfaces/msg/Time")(sec=sec, nanosec=nanosec),
                                     frame_id=frame_id)


def image(stamp_ns: int, frame_id: str, pixels: npt.NDArray[np.generic], encoding: str) -> Any:  # noqa: ANN401
    """sensor_msgs/Image holding ``pixels`` in ``encoding``."""
    step, data = image_codec.encode_raw(pixels, encoding)
    return _t("sensor_msgs/msg/Image")(
        header=header(stamp_ns, frame_id), height=pixels.shape[0], width=pixels.shape[1],
        encoding=encoding, is_bigendian=0, step=step, data=np.frombuffer(data, dtype=np.uint8))


def compressed_image(stamp_ns: int, frame_id: str, format_: str, data: bytes) -> Any:  # noqa: ANN401
    """sensor_msgs/CompressedImage."""
    return _t("sensor_msgs/msg/CompressedImage")(
        header=header(stamp_ns, frame_id), format=format_, data=np.frombuffer(data, dtype=np.uint8))


def camera_info(stamp_ns: int, frame_id: str, intr: CameraIntrinsics) -> Any:  # noqa: ANN401
    """sensor_msgs/CameraInfo of a pinhole camera (P = [K | 0], R = I)."""
    K = intr.K
    P = np.zeros((3, 4))
    P[:, :3] = K
    roi = _t("sensor_msgs/msg/RegionOfInterest")(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return _t("sensor_msgs/msg/CameraInfo")(
        header=header(stamp_ns, frame_id), height=intr.height, width=intr.width,
        distortion_model=intr.distortion_model or "plumb_bob",
        d=np.asarray(intr.distortion or (0.0,) * 5, dtype=np.float64),
        k=K.reshape(-1), r=np.eye(3).reshape(-1), p=P.reshape(-1), binning_x=0, binning_y=0, roi=roi)


def pose(T: npt.ArrayLike) -> Any:  # noqa: ANN401
    """geometry_msgs/Pose of a 4x4 transform."""
    (x, y, z), (qx, qy, qz, qw) = matrix_to_pose(T)
    return _t("geometry_msgs/msg/Pose")(
        position=_t("geometry_msgs/msg/Point")(x=x, y=y, z=z),
        orientation=_t("geometry_msgs/msg/Quaternion")(x=qx, y=qy, z=qz, w=qw))


def object_state(stamp_ns: int, camera_frame: str, object_id: int, T_camera_object: npt.ArrayLike,
                 *, tracking_state: int = 2, confidence: float = 1.0,
                 bbox_center: npt.ArrayLike | None = None, bbox_size: npt.ArrayLike | None = None) -> Any:  # noqa: ANN401
    """unpose_msgs/ObjectState (used for ground truth in bags made by make-bag)."""
    ps = _t("geometry_msgs/msg/PoseStamped")
    center = np.eye(4)
    if bbox_center is not None:
        center[:3, 3] = np.asarray(bbox_center, dtype=np.float64)
    size = np.zeros(3) if bbox_size is None else np.asarray(bbox_size, dtype=np.float64)
    return _t("unpose_msgs/msg/ObjectState")(
        object_id=object_id, object_frame_id=f"unpose/object_{object_id}",
        pose=ps(header=header(stamp_ns, camera_frame), pose=pose(T_camera_object)),
        covariance=np.zeros(36), has_world_pose=False,
        pose_world=ps(header=header(0, ""), pose=pose(np.eye(4))),
        tracking_state=tracking_state, confidence=confidence,
        bbox_center=pose(center),
        bbox_size=_t("geometry_msgs/msg/Vector3")(x=size[0], y=size[1], z=size[2]),
        model_version=0, num_keyframes=0)


def object_array(stamp_ns: int, camera_frame: str, states: list[Any]) -> Any:  # noqa: ANN401
    """unpose_msgs/ObjectArray."""
    return _t("unpose_msgs/msg/ObjectArray")(header=header(stamp_ns, camera_frame), objects=states)


def point_cloud(stamp_ns: int, frame_id: str, points: npt.ArrayLike) -> Any:  # noqa: ANN401
    """sensor_msgs/PointCloud2 of (N, 3) float32 x, y, z (unorganised, little-endian)."""
    xyz = np.ascontiguousarray(np.asarray(points, dtype="<f4").reshape(-1, 3))
    field = _t("sensor_msgs/msg/PointField")
    fields = [field(name=c, offset=4 * k, datatype=7, count=1) for k, c in enumerate("xyz")]  # 7 = FLOAT32
    return _t("sensor_msgs/msg/PointCloud2")(
        header=header(stamp_ns, frame_id), height=1, width=len(xyz), fields=fields, is_bigendian=False,
        point_step=12, row_step=12 * len(xyz), data=np.frombuffer(xyz.tobytes(), dtype=np.uint8), is_dense=True)
