"""unpose_msgs and rviz messages <-> unpose_core records, for the nodes (no algorithm here).

Keyframe images travel raw (rgb8, 32FC1 metres, mono8 mask, 32FC1 certainty). Real keyframes are cut
to their mask's bounding box plus a margin (the principal point shifts with the cut), which keeps a
640x480 frame of a small object at a few hundred KB; the mapper crops the same way anyway.
"""

from __future__ import annotations

import array
from typing import TYPE_CHECKING

import numpy as np
from geometry_msgs.msg import Point, Pose, Quaternion, Vector3
from std_msgs.msg import ColorRGBA
from unpose_msgs.msg import GaussianField as GaussianFieldMsg
from unpose_msgs.msg import Keyframe as KeyframeMsg
from unpose_msgs.msg import KeyframePoses, ObjectArray, ObjectState, ObjectSymmetry
from visualization_msgs.msg import Marker, MarkerArray

from unpose_core.gaussians.field import GaussianArrays
from unpose_core.gaussians.keyframe import Keyframe
from unpose_core.interfaces import CameraIntrinsics
from unpose_core.io.errors import ImageError
from unpose_core.io.messages import pose_to_matrix
from unpose_core.pipeline.records import (
    KeyframeCandidate,
    KeyframePosesRecord,
    ModelRecord,
    RelocalizationAnswer,
    RelocalizationRequest,
    candidate_keyframe_id,
)
from unpose_core.tracking.symmetry import Symmetry, SymmetryElement
from unpose_ros import conversions as cv

if TYPE_CHECKING:
    from collections.abc import Mapping, Sequence

    import numpy.typing as npt

    from unpose_core.interfaces import FloatArray

OBJECT_FRAME = "unpose/object_{}"
"""tf frame of an object model."""


def object_frame(object_id: int) -> str:
    """``unpose/object_<id>``."""
    return OBJECT_FRAME.format(object_id)




# --- keyframes ------------------------------------------------------------------------------------
def keyframe_to_msg(kf: Keyframe, *, object_id: int, keyframe_id: int, stamp_ns: int, frame_id: str,
                    crop_pad_px: int = 32) -> KeyframeMsg:
    """Keyframe message of a mapping keyframe (real ones cropped to the mask, see module docstring)."""
    color, depth, mask, cert, intr = kf.color, kf.depth, kf.mask.astype(bool), kf.certainty, kf.intrinsics
    if not kf.orthographic and mask.any():
        rows, cols = np.nonzero(mask.any(axis=1))[0], np.nonzero(mask.any(axis=0))[0]
        h, w = mask.shape
        y0, y1 = max(0, int(rows[0]) - crop_pad_px), min(h, int(rows[-1]) + 1 + crop_pad_px)
        x0, x1 = max(0, int(cols[0]) - crop_pad_px), min(w, int(cols[-1]) + 1 + crop_pad_px)
        color, depth, mask = color[y0:y1, x0:x1], depth[y0:y1, x0:x1], mask[y0:y1, x0:x1]
        cert = None if cert is None else cert[y0:y1, x0:x1]
        intr = CameraIntrinsics(x1 - x0, y1 - y0, intr.fx, intr.fy, intr.cx - x0, intr.cy - y0,
                                intr.distortion_model, intr.distortion)
    msg = KeyframeMsg(header=cv.header(stamp_ns, frame_id), object_id=object_id, keyframe_id=keyframe_id,
                      is_virtual=kf.is_virtual,
                      projection=KeyframeMsg.PROJECTION_ORTHOGRAPHIC if kf.orthographic
                      else KeyframeMsg.PROJECTION_PINHOLE)
    msg.color = cv.image_msg(np.ascontiguousarray(color), "rgb8", stamp_ns, frame_id)
    msg.depth = cv.image_msg(np.ascontiguousarray(depth, dtype=np.float32), "32FC1", stamp_ns, frame_id)
    msg.mask = cv.image_msg(np.ascontiguousarray(mask, dtype=np.uint8) * 255, "mono8", stamp_ns, frame_id)
    if cert is not None:
        msg.certainty = cv.image_msg(np.ascontiguousarray(cert, dtype=np.float32), "32FC1", stamp_ns, frame_id)
    msg.camera_info = cv.camera_info_from_intrinsics(intr, stamp_ns, frame_id)
    msg.ortho_extent = float(intr.width / intr.fx) if kf.orthographic else 0.0
    msg.pose_object_camera = cv.pose_from_matrix(kf.T_object_camera)
    return msg


def keyframe_from_msg(msg: KeyframeMsg) -> Keyframe:
    """Convert a Keyframe message to a mapping keyframe; ImageError when its images disagree."""
    color = cv.rgb_from_msg(msg.color)
    depth = cv.depth_from_msg(msg.depth)
    mask = cv.labels_from_msg(msg.mask) > 0
    cert = cv.image_to_array(msg.certainty).astype(np.float32) if msg.certainty.width else None
    intr = cv.intrinsics_from_camera_info(msg.camera_info)
    h, w = color.shape[:2]
    shapes = [depth.shape, mask.shape, (intr.height, intr.width)] + ([cert.shape] if cert is not None else [])
    if any(tuple(s) != (h, w) for s in shapes):
        text = f"keyframe {msg.object_id}/{msg.keyframe_id}: image sizes disagree ({shapes} vs {(h, w)})"
        raise ImageError(text)
    return Keyframe(color=color, depth=depth, mask=mask, intrinsics=intr,
                    T_object_camera=cv.matrix_from_pose(msg.pose_object_camera), certainty=cert,
                    is_virtual=bool(msg.is_virtual), orthographic=msg.projection == KeyframeMsg.PROJECTION_ORTHOGRAPHIC)


def candidate_to_msg(candidate: KeyframeCandidate, frame_id: str) -> KeyframeMsg:
    """Keyframe message of a tracking stage's keyframe proposal (with how its pose was found)."""
    msg = keyframe_to_msg(candidate.keyframe, object_id=candidate.object_id, keyframe_id=candidate.keyframe_id,
                          stamp_ns=candidate.stamp_ns, frame_id=frame_id)
    msg.registered = bool(candidate.registered)
    if candidate.T_object_camera_guess is not None:
        msg.has_pose_guess = True
        msg.pose_guess_object_camera = cv.pose_from_matrix(candidate.T_object_camera_guess)
    return msg


def candidate_from_msg(msg: KeyframeMsg) -> KeyframeCandidate:
    """The proposal a Keyframe message carries; ImageError when its images disagree."""
    guess = cv.matrix_from_pose(msg.pose_guess_object_camera) if msg.has_pose_guess else None
    return KeyframeCandidate(int(msg.object_id), int(msg.keyframe_id), cv.stamp_to_ns(msg.header.stamp),
                             keyframe_from_msg(msg), registered=bool(msg.registered), T_object_camera_guess=guess)


def request_to_msg(request: RelocalizationRequest, frame_id: str) -> KeyframeMsg:
    """Keyframe message of a relocalization request (the lost frame's images)."""
    return keyframe_to_msg(request.keyframe, object_id=request.object_id,
                           keyframe_id=candidate_keyframe_id(request.stamp_ns), stamp_ns=request.stamp_ns,
                           frame_id=frame_id)


def request_from_msg(msg: KeyframeMsg) -> RelocalizationRequest:
    """The relocalization request a Keyframe message carries."""
    return RelocalizationRequest(int(msg.object_id), cv.stamp_to_ns(msg.header.stamp), keyframe_from_msg(msg))


def answers_from_msg(msg: ObjectArray) -> list[RelocalizationAnswer]:
    """Relocalization answers (one ObjectState each, stamped with the request's frame)."""
    return [RelocalizationAnswer(int(s.object_id), cv.stamp_to_ns(s.pose.header.stamp),
                                 cv.matrix_from_pose(s.pose.pose)) for s in msg.objects]


# --- models ---------------------------------------------------------------------------------------
def field_to_msg(arrays: GaussianArrays, *, object_id: int, version: int, stamp_ns: int,
                 trust: npt.ArrayLike | None = None) -> GaussianFieldMsg:
    """GaussianField message (packed float32 arrays) in the object frame."""
    msg = GaussianFieldMsg(header=cv.header(stamp_ns, object_frame(object_id)), object_id=object_id,
                           version=version, count=len(arrays))
    msg.means, msg.radii = _f32(arrays.means), _f32(arrays.radii)
    msg.colors, msg.opacities = _f32(arrays.colors), _f32(arrays.opacities)
    if trust is not None:
        msg.trust = _f32(trust)
    return msg


def model_to_msg(record: ModelRecord) -> GaussianFieldMsg:
    """GaussianField message of a mapping stage's model record."""
    return field_to_msg(record.arrays, object_id=record.object_id, version=record.version, stamp_ns=record.stamp_ns,
                        trust=record.trust)


def model_from_msg(msg: GaussianFieldMsg) -> ModelRecord:
    """The model record a GaussianField message carries; ValueError when its sizes disagree."""
    arrays = field_from_msg(msg)
    trust = np.frombuffer(memoryview(msg.trust), dtype=np.float32) if len(msg.trust) else None
    if trust is not None and trust.size != len(arrays):
        text = f"GaussianField of object {msg.object_id}: {trust.size} trust values for {len(arrays)} Gaussians"
        raise ValueError(text)
    return ModelRecord(int(msg.object_id), int(msg.version), arrays, trust, cv.stamp_to_ns(msg.header.stamp))


def _f32(values: npt.ArrayLike) -> array.array[float]:
    """array('f') from numpy bytes: rclpy takes it as is, no per-element Python check."""
    out = array.array("f")
    out.frombytes(np.ascontiguousarray(values, dtype=np.float32).tobytes())
    return out


def field_from_msg(msg: GaussianFieldMsg) -> GaussianArrays:
    """Arrays of a GaussianField message; ValueError when the counts disagree."""
    n = int(msg.count)
    means, radii, colors, opac = (np.frombuffer(memoryview(a), dtype=np.float32) if len(a) else np.zeros(0, np.float32)
                                  for a in (msg.means, msg.radii, msg.colors, msg.opacities))
    if (means.size, radii.size, colors.size, opac.size) != (3 * n, n, 3 * n, n):
        text = f"GaussianField of object {msg.object_id}: count {n} disagrees with its array sizes"
        raise ValueError(text)
    return GaussianArrays(means.reshape(n, 3), radii, colors.reshape(n, 3), opac)


def keyframe_poses_to_msg(object_id: int, graph_version: int, poses: Mapping[int, tuple[FloatArray, bool]],
                          stamp_ns: int) -> KeyframePoses:
    """KeyframePoses of ``{keyframe_id: (T_object_camera, is_fixed)}``."""
    ids = sorted(poses)
    return KeyframePoses(header=cv.header(stamp_ns, object_frame(object_id)), object_id=object_id,
                         graph_version=graph_version, keyframe_ids=ids, is_fixed=[bool(poses[i][1]) for i in ids],
                         poses_object_camera=[cv.pose_from_matrix(poses[i][0]) for i in ids])


def keyframe_poses_from_msg(msg: KeyframePoses) -> dict[int, FloatArray]:
    """``{keyframe_id: T_object_camera}``."""
    return {int(i): cv.matrix_from_pose(p) for i, p in zip(msg.keyframe_ids, msg.poses_object_camera, strict=True)}


def poses_record_to_msg(record: KeyframePosesRecord) -> KeyframePoses:
    """KeyframePoses of a backend stage's record."""
    return keyframe_poses_to_msg(record.object_id, record.graph_version,
                                 {k: (T, k in record.fixed) for k, T in record.poses.items()}, record.stamp_ns)


def poses_record_from_msg(msg: KeyframePoses) -> KeyframePosesRecord:
    """The record a KeyframePoses message carries."""
    fixed = frozenset(int(i) for i, f in zip(msg.keyframe_ids, msg.is_fixed, strict=True) if f)
    return KeyframePosesRecord(int(msg.object_id), int(msg.graph_version), keyframe_poses_from_msg(msg), fixed,
                               cv.stamp_to_ns(msg.header.stamp))


# --- grasp-planner outputs ----------------------------------------------------------------------------
def bbox_of(points: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Box of a model in its own frame: centre and side lengths (0.5-99.5 percentiles, axis-aligned)."""
    if len(points) < 2:
        return np.zeros(3), np.zeros(3)
    lo, hi = np.percentile(points, [0.5, 99.5], axis=0)
    return (lo + hi) / 2.0, hi - lo


def object_state(object_id: int, *, stamp_ns: int, camera_frame: str, state: int,
                 T_camera_object: FloatArray | None, covariance: FloatArray | None, confidence: float,
                 model_version: int, num_keyframes: int, bbox: tuple[FloatArray, FloatArray] | None,
                 T_world_camera: FloatArray | None = None, world_frame: str = "") -> ObjectState:
    """One ObjectState; pose fields stay zero when there is no estimate."""
    msg = ObjectState(object_id=object_id, object_frame_id=object_frame(object_id), tracking_state=state,
                      confidence=float(confidence), model_version=model_version, num_keyframes=num_keyframes)
    msg.pose.header = cv.header(stamp_ns, camera_frame)
    if T_camera_object is not None:
        msg.pose.pose = cv.pose_from_matrix(T_camera_object)
        if T_world_camera is not None:
            msg.has_world_pose = True
            msg.pose_world = cv.pose_stamped_from_matrix(T_world_camera @ T_camera_object, stamp_ns, world_frame)
    if covariance is not None:
        msg.covariance = [float(x) for x in np.asarray(covariance, dtype=np.float64).reshape(36)]
    if bbox is not None:
        centre, size = bbox
        msg.bbox_center = Pose(position=Point(x=float(centre[0]), y=float(centre[1]), z=float(centre[2])),
                               orientation=Quaternion(w=1.0))
        msg.bbox_size = Vector3(x=float(size[0]), y=float(size[1]), z=float(size[2]))
    return msg


def symmetry_msg(object_id: int, model_version: int, symmetry: Symmetry) -> ObjectSymmetry:
    """unpose_msgs/ObjectSymmetry of a model's detected symmetries."""
    transforms = [cv.transform_stamped_from_matrix(e.T, 0, "", "").transform for e in symmetry.discrete]
    return ObjectSymmetry(
        object_id=object_id, model_version=model_version, kind=symmetry.kind, transforms=transforms,
        transforms_look_alike=[bool(e.appearance) for e in symmetry.discrete],
        axes=[Vector3(x=float(a[0]), y=float(a[1]), z=float(a[2])) for a, _ in symmetry.continuous_axes],
        axis_points=[Point(x=float(p[0]), y=float(p[1]), z=float(p[2])) for _, p in symmetry.continuous_axes],
        axes_look_alike=[bool(x) for x in symmetry.continuous_appearance])


def symmetry_from_msg(msg: ObjectSymmetry) -> Symmetry:
    """The :class:`Symmetry` an ObjectSymmetry carries (what a planner in Python reads back)."""
    discrete = tuple(SymmetryElement(pose_to_matrix(t.translation, t.rotation), float("nan"), bool(same))
                     for t, same in zip(msg.transforms, msg.transforms_look_alike, strict=True))
    axes = tuple((np.array([a.x, a.y, a.z]), np.array([p.x, p.y, p.z])) for a, p in zip(msg.axes, msg.axis_points,
                                                                                         strict=True))
    return Symmetry(discrete, axes, tuple(bool(x) for x in msg.axes_look_alike))


_STATE_COLOURS = {ObjectState.TRACKING_OK: (0.1, 0.9, 0.2), ObjectState.TRACKING_LOST: (0.9, 0.1, 0.1),
                  ObjectState.TRACKING_RELOCALIZING: (0.9, 0.6, 0.1)}
_STATE_NAMES = {0: "uninitialized", 1: "initializing", 2: "ok", 3: "lost", 4: "relocalizing"}


def markers(states: Sequence[ObjectState], stamp_ns: int, camera_frame: str) -> MarkerArray:
    """rviz: per object a box (model extent, coloured by state) and a text label, in the camera frame."""
    out = MarkerArray(markers=[Marker(action=Marker.DELETEALL)])
    for s in states:
        if s.pose.pose.orientation.w == 0 and s.pose.pose.orientation.z == 0 and s.pose.pose.orientation.x == 0 \
                and s.pose.pose.orientation.y == 0:
            continue  # no estimate yet
        r, g, b = _STATE_COLOURS.get(s.tracking_state, (0.6, 0.6, 0.6))
        T = cv.matrix_from_pose(s.pose.pose) @ cv.matrix_from_pose(s.bbox_center)
        box = Marker(header=cv.header(stamp_ns, camera_frame), ns="unpose/boxes", id=int(s.object_id),
                     type=Marker.CUBE, action=Marker.ADD, pose=cv.pose_from_matrix(T),
                     color=ColorRGBA(r=r, g=g, b=b, a=0.4))
        box.scale = Vector3(x=max(s.bbox_size.x, 1e-3), y=max(s.bbox_size.y, 1e-3), z=max(s.bbox_size.z, 1e-3))
        label = Marker(header=cv.header(stamp_ns, camera_frame), ns="unpose/labels", id=int(s.object_id),
                       type=Marker.TEXT_VIEW_FACING, action=Marker.ADD, pose=cv.pose_from_matrix(T),
                       text=f"{s.object_id} {_STATE_NAMES.get(s.tracking_state, '?')} {s.confidence:.2f}",
                       color=ColorRGBA(r=1.0, g=1.0, b=1.0, a=1.0))
        label.scale.z = 0.02
        out.markers += [box, label]
    return out
