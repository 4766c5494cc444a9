"""tracking_node: images + masks + Gaussian fields -> object poses for a grasp planner, keyframe candidates.

In: colour, depth, camera_info, instance labels (synchronized, sensor-data QoS, latest-only worker);
``unpose/gaussian_fields`` (transient local); ``unpose/keyframe_poses`` (which views the model has);
``unpose/relocalization`` (ObjectArray of pose hints from the backend).
Out per frame: ``unpose/objects`` (ObjectArray), ``unpose/object_<id>/pose`` (PoseStamped), ``/tf``
(camera optical frame -> ``unpose/object_<id>``, objects in TRACKING_OK only), ``unpose/markers``
(MarkerArray); ``unpose/keyframe_candidates`` (a well-tracked view of a new side) and
``unpose/relocalization_requests`` (a frame of a lost object, at most one per ``relocalization_period_s``).
Core calls: :class:`unpose_core.tracking.Tracker` per object, on :class:`ObjectModel` s of the fields.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from geometry_msgs.msg import PoseStamped
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.parameter import Parameter
from tf2_msgs.msg import TFMessage
from unpose_msgs.msg import GaussianField as GaussianFieldMsg
from unpose_msgs.msg import Keyframe as KeyframeMsg
from unpose_msgs.msg import KeyframePoses, ObjectArray, ObjectState
from visualization_msgs.msg import MarkerArray

from unpose_core.errors import UnposeError
from unpose_core.gaussians.field import GaussianField
from unpose_core.gaussians.mapping import Keyframe
from unpose_core.io.errors import ImageError
from unpose_core.session import SessionConfig, is_new_side
from unpose_core.tracking import ObjectModel, Tracker, TrackingState, TrackResult
from unpose_core.tracking.observation import clean_depth
from unpose_ros import conversions as cv
from unpose_ros.nodes import messages
from unpose_ros.nodes.base import UnposeNode, latched_qos, reliable_qos
from unpose_ros.nodes.frames import FrameInput, count_frame_problems, decode_frame
from unpose_ros.nodes.model_store import ModelStore

if TYPE_CHECKING:
    from collections.abc import Sequence

    from unpose_core.interfaces import FloatArray, RgbdFrame
    from unpose_core.io.sync import SyncGroup


@dataclass
class ObjectTrack:
    """Tracking state of one object."""

    tracker: Tracker
    version: int
    bbox: tuple[FloatArray, FloatArray]
    diameter: float
    last_candidate_ns: int = -(1 << 62)
    last_request_ns: int = -(1 << 62)


def is_real_keyframe(keyframe_id: int) -> bool:
    """Real keyframes are id 0 (first view) and the stamp-based candidate ids (high bit set)."""
    return keyframe_id == 0 or keyframe_id >= 1 << 31


def pose_covariance(result: TrackResult) -> FloatArray:
    """The tracker's 6x6 covariance (x y z rx ry rz); a frame without one gets 1 m^2 and pi^2 rad^2."""
    if result.covariance is not None and result.state == TrackingState.OK:
        return result.covariance
    return np.diag([1.0] * 3 + [math.pi ** 2] * 3)


class TrackingNode(UnposeNode):
    """One tracker per object with a model; every synchronized frame gets an ObjectArray."""

    def __init__(self, **kwargs: Any) -> None:  # noqa: ANN401
        """Declare parameters, reload models from ``model_dir``, subscribe."""
        super().__init__("unpose_tracking", **kwargs)
        self.config = self.declare_config("session", SessionConfig())
        self.objects_wanted = set(self.param("objects", [0], "object ids to track; [0] = all")) - {0}
        self.camera_frame = self.param("camera_frame", "", "override of the images' frame_id")
        self.world_frame = self.param("world_frame", "", "also report poses in this frame (see world_T_camera)")
        T_wc = self.param("world_T_camera", Parameter.Type.DOUBLE_ARRAY,
                          "fixed camera pose in world_frame (16 values, row-major); unset = from /tf (direct edge)")
        self.T_world_camera: FloatArray | None = None if T_wc is None else np.asarray(T_wc, np.float64).reshape(4, 4)
        self.candidate_interval_ns = round(self.param("candidate_min_interval_s", 0.5,
                                                      "at most one keyframe candidate per object per this "
                                                      "(stamp time)") * 1e9)
        self.request_interval_ns = round(self.param("relocalization_period_s", 1.0,
                                                    "at most one relocalization request per this") * 1e9)
        self.publish_tf = self.param("publish_tf", True, "broadcast camera -> object frames on /tf")
        self.tracks: dict[int, ObjectTrack] = {}
        self._track_lock = threading.Lock()
        """Held while a tracker runs or its model is swapped (frame worker vs. model callback)."""
        self._pending_reloc: dict[int, FloatArray] = {}
        self._keyframe_poses: dict[int, dict[int, FloatArray]] = {}
        self._tf_world_camera: FloatArray | None = None
        self._lock = threading.Lock()
        self.objects_pub = self.create_publisher(ObjectArray, "unpose/objects", reliable_qos(10))
        self.tf_pub = self.create_publisher(TFMessage, "/tf", reliable_qos(100))
        self.markers_pub = self.create_publisher(MarkerArray, "unpose/markers", reliable_qos(10))
        self.candidates_pub = self.create_publisher(KeyframeMsg, "unpose/keyframe_candidates", reliable_qos(10))
        self.requests_pub = self.create_publisher(KeyframeMsg, "unpose/relocalization_requests", reliable_qos(10))
        self.pose_pubs: dict[int, Any] = {}
        model_dir = self.param("model_dir", "", "reload models saved by mapping_node from here at start")
        depth = self.param("history_depth", 32, "transient-local history of the model topics")
        if model_dir:
            self._restore(ModelStore(model_dir))
        self.create_subscription(GaussianFieldMsg, "unpose/gaussian_fields", self._on_field, latched_qos(depth),
                                 callback_group=MutuallyExclusiveCallbackGroup())
        self.create_subscription(KeyframePoses, "unpose/keyframe_poses", self._on_poses, latched_qos(depth))
        self.create_subscription(ObjectArray, "unpose/relocalization", self._on_relocalization, reliable_qos(10))
        if self.world_frame and self.T_world_camera is None:
            self.create_subscription(TFMessage, "/tf", self._on_tf, reliable_qos(100))
            self.create_subscription(TFMessage, "/tf_static", self._on_tf, latched_qos(100))
        self.worker = self.make_worker("tracking", self._handle, capacity=1)
        self.inputs = FrameInput(self, lambda g: self.worker.submit((g, time.perf_counter())))

    # --- models -----------------------------------------------------------------------------------
    def _restore(self, store: ModelStore) -> None:
        models, problems = store.load_all()
        for problem in problems:
            self.stats.inc("models.load_errors")
            self.get_logger().error(f"cannot reload a model: {problem}")
        for object_id, stored in models.items():
            self._set_model(object_id, stored.field, stored.meta.version)
            self.stats.inc("models.reloaded")

    def _on_field(self, msg: GaussianFieldMsg) -> None:
        # Runs on an executor thread (own callback group), beside the frame worker: the swap takes the lock.
        object_id = int(msg.object_id)
        track = self.tracks.get(object_id)
        if track is not None and msg.version <= track.version:
            return
        try:
            self._set_model(object_id, GaussianField.from_arrays(messages.field_from_msg(msg)), int(msg.version))
        except (UnposeError, ValueError) as err:
            self.stats.inc("models.bad")
            self.get_logger().warning(f"object {object_id}: unusable model v{msg.version}: {err}")
            return
        self.publish_stats()  # at once: replays wait for tracking to hold the model

    def _set_model(self, object_id: int, gaussian_field: GaussianField, version: int) -> None:
        t0 = time.perf_counter()
        model = ObjectModel.from_field(gaussian_field, version=version, min_opacity=self.config.model_min_opacity,
                                       max_points=self.config.model_max_points)
        with self._track_lock:
            self._swap_model(object_id, model, gaussian_field, version)
        self.stats.inc("models.applied")
        self.stats.timing("model_update", time.perf_counter() - t0)
        self.get_logger().info(f"object {object_id}: tracking against model v{version} ({len(model.points)} points)")

    def _swap_model(self, object_id: int, model: ObjectModel, gaussian_field: GaussianField, version: int) -> None:
        track = self.tracks.get(object_id)
        if track is None:
            tracker = self.config.tracker.setup(model, gaussian_field)
            first = self._keyframe_poses.get(object_id, {}).get(0)
            if first is not None:  # start from the pose of the first view; re-registers if it moved
                tracker.reset(np.linalg.inv(first))
            self.tracks[object_id] = ObjectTrack(tracker, version, messages.bbox_of(model.points), model.diameter)
        else:
            track.tracker.set_model(model, gaussian_field)
            track.version, track.bbox, track.diameter = version, messages.bbox_of(model.points), model.diameter

    def _on_poses(self, msg: KeyframePoses) -> None:
        with self._lock:
            self._keyframe_poses[int(msg.object_id)] = messages.keyframe_poses_from_msg(msg)

    def _on_relocalization(self, msg: ObjectArray) -> None:
        with self._lock:
            for state in msg.objects:
                self._pending_reloc[int(state.object_id)] = cv.matrix_from_pose_stamped(state.pose)
        self.stats.inc("relocalization.received", len(msg.objects))

    def _on_tf(self, msg: TFMessage) -> None:
        for t in msg.transforms:
            if t.header.frame_id == self.world_frame and t.child_frame_id == (self.camera_frame or t.child_frame_id):
                self._tf_world_camera = cv.matrix_from_transform(t)

    # --- frames -----------------------------------------------------------------------------------
    def _handle(self, items: list[tuple[SyncGroup[Any], float]]) -> None:
        group, received = items[0]
        try:
            frame = decode_frame(group)
        except (ImageError, ValueError) as err:
            self.stats.inc("frames.bad")
            self.get_logger().warning(f"bad frame at {group.stamp_ns} ns: {err}", throttle_duration_sec=5.0)
            return
        count_frame_problems(self, frame)
        camera_frame = self.camera_frame or frame.frame_id
        seen = set(frame.object_ids())
        with self._track_lock:
            known = set(self.tracks)
        ids = sorted((seen | known) - {0})
        ids = [i for i in ids if not self.objects_wanted or i in self.objects_wanted]
        T_wc = self.T_world_camera if self.T_world_camera is not None else self._tf_world_camera
        states: list[ObjectState] = []
        transforms = []
        for object_id in ids:
            with self._track_lock:
                state = self._track(object_id, frame, camera_frame, T_wc)
            states.append(state)
            if state.tracking_state == ObjectState.TRACKING_OK and self.publish_tf:
                transforms.append(cv.transform_stamped_from_matrix(
                    cv.matrix_from_pose(state.pose.pose), frame.stamp_ns, camera_frame, state.object_frame_id))
        self.publish(self.objects_pub, ObjectArray(header=cv.header(frame.stamp_ns, camera_frame), objects=states))
        if transforms:
            self.publish(self.tf_pub, TFMessage(transforms=transforms))
        self.publish(self.markers_pub, messages.markers(states, frame.stamp_ns, camera_frame))
        self.stats.inc("frames.tracked")
        self.stats.timing("frame_latency", time.perf_counter() - received)

    def _track(self, object_id: int, frame: RgbdFrame, camera_frame: str, T_wc: FloatArray | None) -> ObjectState:
        track = self.tracks.get(object_id)
        if track is None:
            return messages.object_state(object_id, stamp_ns=frame.stamp_ns, camera_frame=camera_frame,
                                         state=ObjectState.TRACKING_INITIALIZING, T_camera_object=None,
                                         covariance=None, confidence=0.0, model_version=0, num_keyframes=0, bbox=None)
        mask = frame.labels == object_id if frame.labels is not None else np.zeros(frame.depth.shape, bool)
        with self._lock:
            hint = self._pending_reloc.pop(object_id, None)
        if hint is not None and track.tracker.state != TrackingState.OK:
            track.tracker.reset(hint)
            self.stats.inc("relocalization.applied")
        t0 = time.perf_counter()
        try:
            result = track.tracker.track(frame, mask)
        except (UnposeError, ValueError, np.linalg.LinAlgError) as err:
            self.stats.inc("track.errors")
            self.get_logger().warning(f"object {object_id}: tracking failed: {err}", throttle_duration_sec=5.0)
            result = TrackResult(track.tracker.T_camera_object, TrackingState.LOST, 0.0, 0.0, float("inf"),
                                 reason=str(err))
        self.stats.timing("track", time.perf_counter() - t0)
        self.stats.inc(f"track.state.{result.state.name.lower()}")
        T = result.T_camera_object
        with self._lock:
            num_keyframes = len(self._keyframe_poses.get(object_id, {}))
        state = messages.object_state(
            object_id, stamp_ns=frame.stamp_ns, camera_frame=camera_frame, state=int(result.state), T_camera_object=T,
            covariance=pose_covariance(result), confidence=result.score,
            model_version=track.version, num_keyframes=num_keyframes, bbox=track.bbox, T_world_camera=T_wc,
            world_frame=self.world_frame)
        if T is not None:
            self.publish(self._pose_pub(object_id), state.pose)
            self._maybe_send_keyframe(object_id, track, frame, mask, result)
        return state

    def _pose_pub(self, object_id: int) -> Any:  # noqa: ANN401
        if object_id not in self.pose_pubs:
            self.pose_pubs[object_id] = self.create_publisher(PoseStamped, f"unpose/object_{object_id}/pose",
                                                              reliable_qos(10))
        return self.pose_pubs[object_id]

    def _maybe_send_keyframe(self, object_id: int, track: ObjectTrack, frame: RgbdFrame, mask: np.ndarray,
                             result: TrackResult) -> None:
        T_oc = np.linalg.inv(result.T_camera_object)  # type: ignore[arg-type]
        kf = None
        if result.state == TrackingState.OK:
            if result.score < self.config.keyframe_min_score or \
                    frame.stamp_ns - track.last_candidate_ns < self.candidate_interval_ns:
                return
            with self._lock:
                real = [T for i, T in self._keyframe_poses.get(object_id, {}).items() if is_real_keyframe(i)]
            if not is_new_side(T_oc, real, self.config.keyframe_min_angle_deg):
                return
            track.last_candidate_ns = frame.stamp_ns
            pub, counter = self.candidates_pub, "keyframes.candidates"
        elif result.state == TrackingState.LOST and frame.stamp_ns - track.last_request_ns >= self.request_interval_ns:
            track.last_request_ns = frame.stamp_ns
            pub, counter = self.requests_pub, "relocalization.requests"
        else:
            return
        if int(mask.sum()) == 0:
            return
        kf = Keyframe(frame.color, clean_depth(frame.depth), mask, frame.intrinsics, T_oc)
        kf_id = messages.candidate_keyframe_id(frame.stamp_ns)
        self.publish(pub, messages.keyframe_to_msg(kf, object_id=object_id, keyframe_id=kf_id, stamp_ns=frame.stamp_ns,
                                                   frame_id=self.camera_frame or frame.frame_id))
        self.stats.inc(counter)

    def snapshot(self) -> dict[str, Any]:
        """Stats plus each object's tracking state and model version."""
        snap = super().snapshot()
        snap["objects"] = {str(i): {"state": t.tracker.state.name, "model_version": t.version}
                           for i, t in list(self.tracks.items())}
        return snap




def main(argv: Sequence[str] | None = None) -> int:
    """``python -m unpose_ros.nodes.tracking_node [--ros-args ...]``."""
    from unpose_ros.nodes.runner import run  # noqa: PLC0415

    return run(["tracking"], argv)


if __name__ == "__main__":
    sys.exit(main())
