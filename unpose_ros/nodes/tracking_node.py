"""tracking_node: hosts one :class:`unpose_core.pipeline.TrackingStage` per object.

In: colour, depth, camera_info, instance labels (synchronized, sensor-data QoS, latest-only worker);
``unpose/gaussian_fields`` (transient local: the models, with trust); ``unpose/keyframe_poses``
(the real keyframes the keyframe policy compares with); ``unpose/relocalization`` (the backend's
hints, stamped with the request's frame); ``unpose/capture_keyframe`` (std_msgs/Header: make the
frame with this stamp a keyframe candidate, e.g. when the arm reaches a viewpoint); ``/tf``.
Out per frame: ``unpose/objects`` (ObjectArray), ``unpose/object_<id>/pose`` (PoseStamped), ``/tf``
(camera optical frame -> ``unpose/object_<id>``, objects in TRACKING_OK only), ``unpose/markers``;
``unpose/detections`` (vision_msgs/Detection3DArray of the objects in TRACKING_OK);
``unpose/keyframe_candidates`` and ``unpose/relocalization_requests``. Per model version:
``unpose/symmetries`` (ObjectSymmetry, transient local: every object's latest).

Camera poses from TF (``world_frame`` set): ``T_world_camera`` is looked up at each frame's stamp
through the whole chain (``base_link -> ... -> camera_color_optical_frame``); a missing or stale
transform is a counted drop (``tf.<reason>``), never a guess. With ``tf_camera_poses: guess`` the
pose it implies for a static object is the tracker's starting point (odometry, forward kinematics);
with ``exact`` it is taken as the object's pose (a calibrated arm) and keyframes are placed there.
"""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np
from geometry_msgs.msg import PoseStamped
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.parameter import Parameter
from std_msgs.msg import Header
from tf2_msgs.msg import TFMessage
from unpose_msgs.msg import GaussianField as GaussianFieldMsg
from unpose_msgs.msg import Keyframe as KeyframeMsg
from unpose_msgs.msg import KeyframePoses, ObjectArray, ObjectState, ObjectSymmetry
from vision_msgs.msg import Detection3DArray
from visualization_msgs.msg import MarkerArray

from unpose_core.errors import UnposeError
from unpose_core.geometry.errors import TransformError
from unpose_core.geometry.tf_buffer import TransformBufferConfig
from unpose_core.io.errors import ImageError
from unpose_core.pipeline import SessionConfig
from unpose_core.pipeline.identity import GateReport, IdentityGate
from unpose_core.pipeline.records import ModelRecord, TrackOutcome
from unpose_core.tracking import TrackingState, icp_kernels
from unpose_ros import conversions as cv
from unpose_ros.nodes import messages
from unpose_ros.nodes.base import KeyedLatch, UnposeNode, latched_qos, reliable_qos
from unpose_ros.nodes.detections import detections_from_states
from unpose_ros.nodes.frames import FrameInput, count_frame_problems, decode_frame
from unpose_ros.nodes.model_store import ModelStore
from unpose_ros.nodes.object_tracks import ObjectTrack, ObjectTracks, pose_covariance
from unpose_ros.nodes.track_threads import TrackThreads
from unpose_ros.tf_listener import TfListener

if TYPE_CHECKING:
    from collections.abc import Sequence

    from unpose_core.interfaces import FloatArray, RgbdFrame
    from unpose_core.io.sync import SyncGroup
    from unpose_core.pipeline.records import RelocalizationAnswer, RelocalizationRequest
    from unpose_core.tracking.symmetry import Symmetry


class TrackingNode(UnposeNode):
    """One tracking stage per object with a model; every synchronized frame gets an ObjectArray."""

    def __init__(self, **kwargs: Any) -> None:  # noqa: ANN401
        """Declare parameters, reload models from ``model_dir``, subscribe."""
        super().__init__("unpose_tracking", **kwargs)
        self.config = self.declare_config("session", SessionConfig())
        self.objects_wanted = set(self.param("objects", [0], "object ids to track; [0] = all")) - {0}
        self.camera_frame = self.param("camera_frame", "", "override of the images' frame_id")
        self.world_frame = self.param("world_frame", "", "also report poses in this frame (camera pose from /tf)")
        T_wc = self.param("world_T_camera", Parameter.Type.DOUBLE_ARRAY,
                          "fixed camera pose in world_frame (16 values, row-major); unset = from /tf")
        self.T_world_camera: FloatArray | None = None if T_wc is None else np.asarray(T_wc, np.float64).reshape(4, 4)
        self.tf_mode = self.param("tf_camera_poses", "none",
                                  "none | guess | exact: use the TF camera pose as the tracker's start, or as the pose")
        if self.tf_mode not in ("none", "guess", "exact"):
            msg = f"tf_camera_poses must be none, guess or exact, not {self.tf_mode!r}"
            raise ValueError(msg)
        self.tf_rotation_sigma_deg = self.declare_parameter("tf_rotation_sigma_deg", -1.0, ParameterDescriptor(
            description="with tf_camera_poses guess: how far the TF pose's rotation may be off (deg; an arm's "
                        "hand-eye error, a SLAM system's drift): the pose is held near it; < 0 = not held; "
                        "may change at run time",
        )).value
        self.per_frame = self.declare_parameter("estimation", "tracking", ParameterDescriptor(
            description="tracking | per-frame (every frame registered from the model alone); may change at run time",
        )).value == "per-frame"
        self.request_interval_ns = round(self.param("relocalization_period_s", 1.0,
                                                    "at most one relocalization request per this") * 1e9)
        self.reloc_wait_s = self.param("relocalization_wait_s", 0.0,
                                       "wait this long for the backend's answer before publishing a lost frame "
                                       "(0 = apply it to a later frame; lockstep replays set it)")
        self.publish_tf = self.param("publish_tf", True, "broadcast camera -> object frames on /tf")
        self.provisional_tracking = self.param(
            "provisional_tracking", True, "track a new object's first-view surface (model_version 0) until its "
                                          "first model comes; its object frame changes then")
        self.tracks = ObjectTracks(self.config, self._publish_symmetry)
        self._records: dict[int, ModelRecord] = {}
        """The latest model of every object, also of those evicted (rebuilt when they come back)."""
        self._evicted: set[int] = set()
        self.gate = IdentityGate(replace(self.config.identity, stable_frames=1))
        self._create_executors()
        self._lock = threading.Condition()
        self._answers: dict[tuple[int, int], RelocalizationAnswer] = {}
        self._capture: set[int] = set()
        model_dir = self.param("model_dir", "", "reload models saved by mapping_node from here at start")
        depth = self.param("history_depth", 32, "transient-local history of the model topics")
        self._create_publishers(depth)
        self.tf = None
        if self.world_frame and self.T_world_camera is None:
            cache = self.param("tf_cache_s", 60.0, "TF history kept, seconds")
            self.tf = TfListener(self, TransformBufferConfig(cache_time_s=cache).setup(), count=self.stats.inc)
        # The compiled ICP kernel loads (on a fresh clone: compiles) now, before frames can queue behind it.
        self.get_logger().info(f"ICP kernels ({icp_kernels.backend()}) ready in {icp_kernels.warm_up():.1f} s")
        if model_dir:
            self._restore(ModelStore(model_dir))
        # Swaps take 0.2-0.5 s (closest-point tables): on their own worker, never in an executor callback.
        self.model_worker = self.make_worker("models", self._apply_fields, capacity=64, batch=True)
        self.create_subscription(GaussianFieldMsg, "unpose/gaussian_fields", self.model_worker.submit,
                                 latched_qos(depth))
        self.create_subscription(KeyframePoses, "unpose/keyframe_poses", self._on_poses, latched_qos(depth))
        self.create_subscription(ObjectArray, "unpose/relocalization", self._on_relocalization, reliable_qos(10))
        self.create_subscription(Header, "unpose/capture_keyframe", self._on_capture, reliable_qos(10))
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.worker = self.make_worker("tracking", self._handle, capacity=1)
        self.inputs = FrameInput(self, lambda g: self.worker.submit((g, time.perf_counter())),
                                 on_time_reset=self._on_time_reset)

    def _create_executors(self) -> None:
        """Threads for the objects of a frame, and the one that runs deferred registrations."""
        threads = self.param("tracking_threads", 2, "objects tracked in parallel per frame (the ICP kernels "
                                                    "release the GIL); 1 = one after the other")
        registration = self.param("registration", "background",
                                  "background | inline: a frame that needs a global registration (0.2-0.3 s) "
                                  "answers RELOCALIZING at once while it runs beside the stream, or waits for it "
                                  "(lockstep replays and the benchmark, where every frame must get its answer)")
        if registration not in ("background", "inline"):
            msg = f"registration must be background or inline, not {registration!r}"
            raise ValueError(msg)
        registration_threads = self.param("registration_threads", 2, "background registrations that run at once "
                                          "(each for its own object; a camera jump loses every object together)")
        self.threads = TrackThreads(self, self.tracks, threads=max(1, threads), background=registration == "background",
                                    background_threads=registration_threads)

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        """``estimation`` and ``tf_rotation_sigma_deg`` may change while running.

        A benchmark switches to per-frame for its test frames, and gives each reference its odometry's drift.
        """
        for p in params:
            if p.name == "estimation":
                if p.value not in ("tracking", "per-frame"):
                    return SetParametersResult(successful=False, reason="estimation: tracking or per-frame")
                self.per_frame = p.value == "per-frame"
            elif p.name == "tf_rotation_sigma_deg":
                if not isinstance(p.value, float) or not np.isfinite(p.value):
                    return SetParametersResult(successful=False, reason="tf_rotation_sigma_deg: a finite number")
                self.tf_rotation_sigma_deg = p.value
        return SetParametersResult(successful=True)

    # --- models and backend answers ---------------------------------------------------------------
    def _restore(self, store: ModelStore) -> None:
        models, problems = store.load_all()
        for problem in problems:
            self.stats.inc("models.load_errors")
            self.get_logger().error(f"cannot reload a model: {problem}")
        for object_id, stored in models.items():
            self._set_model(ModelRecord(object_id, stored.meta.version, stored.field.to_arrays(), None,
                                        stored.meta.stamp_ns))
            self.stats.inc("models.reloaded")

    def _create_publishers(self, depth: int) -> None:
        self.objects_pub = self.create_publisher(ObjectArray, "unpose/objects", reliable_qos(10))
        self.tf_pub = self.create_publisher(TFMessage, "/tf", reliable_qos(100))
        self.markers_pub = self.create_publisher(MarkerArray, "unpose/markers", reliable_qos(10))
        # What isaac_ros_foundationpose and most grasp pipelines read: one Detection3D per tracked object.
        self.detections_pub = self.create_publisher(Detection3DArray, "unpose/detections", reliable_qos(10))
        self.candidates_pub = self.create_publisher(KeyframeMsg, "unpose/keyframe_candidates", reliable_qos(10))
        self.requests_pub = self.create_publisher(KeyframeMsg, "unpose/relocalization_requests", reliable_qos(10))
        self.symmetries = KeyedLatch(self, ObjectSymmetry, "unpose/symmetries", depth)
        self.pose_pubs: dict[int, Any] = {}

    def _apply_fields(self, msgs: list[GaussianFieldMsg]) -> None:
        """The newest pending model of each object (older pending versions are superseded), beside the frames."""
        newest: dict[int, GaussianFieldMsg] = {}
        for msg in msgs:
            if msg.object_id not in newest or msg.version >= newest[msg.object_id].version:
                newest[msg.object_id] = msg
        self.stats.inc("models.superseded", len(msgs) - len(newest))
        for msg in newest.values():
            try:
                self._set_model(messages.model_from_msg(msg))
            except ValueError as err:
                self.stats.inc("models.bad")
                self.get_logger().warning(f"object {msg.object_id}: unusable model v{msg.version}: {err}")
        self.publish_stats()  # at once: replays wait for tracking to hold the model

    def _set_model(self, record: ModelRecord) -> None:
        t0 = time.perf_counter()
        self._records[record.object_id] = record
        with self._lock:
            self.gate.mark_modelled(record.object_id)
        try:
            points = self.tracks.swap_model(record)
        except UnposeError as err:
            self.stats.inc("models.bad")
            self.get_logger().warning(f"object {record.object_id}: unusable model v{record.version}: {err}")
            return
        if points is None:
            return
        self.stats.inc("models.applied")
        self.stats.timing("model_update", time.perf_counter() - t0)
        self.get_logger().info(f"object {record.object_id}: tracking against model v{record.version} "
                               f"({points} points)")

    def _publish_symmetry(self, object_id: int, version: int, symmetry: Symmetry) -> None:
        """Called before any pose is tracked against this version: its symmetry goes out first."""
        self.symmetries.publish(object_id, messages.symmetry_msg(object_id, version, symmetry))

    def _on_poses(self, msg: KeyframePoses) -> None:
        self.tracks.set_keyframe_poses(messages.poses_record_from_msg(msg))

    def _on_relocalization(self, msg: ObjectArray) -> None:
        with self._lock:
            for answer in messages.answers_from_msg(msg):
                self._answers[(answer.object_id, answer.stamp_ns)] = answer
            while len(self._answers) > 64:  # answers nobody waits for any more
                self._answers.pop(next(iter(self._answers)))
            self._lock.notify_all()
        self.stats.inc("relocalization.received", len(msg.objects))

    def _on_capture(self, msg: Header) -> None:
        with self._lock:
            self._capture.add(cv.stamp_to_ns(msg.stamp))
        self.stats.inc("keyframes.capture_requests")

    def _on_time_reset(self) -> None:
        self.tracks.reset_motion()
        self.stats.inc("tracking.time_resets")

    # --- frames -----------------------------------------------------------------------------------
    def _camera_pose(self, frame: RgbdFrame, camera_frame: str) -> FloatArray | None:
        if self.T_world_camera is not None or self.tf is None:
            return self.T_world_camera
        try:
            return self.tf.lookup(self.world_frame, camera_frame, frame.stamp_ns)
        except TransformError as err:
            self.stats.inc(f"tf.{err.reason}")
            self.warn_throttled("tf", f"no camera pose at {frame.stamp_ns} ns: {err}")
            return None

    def _handle(self, items: list[tuple[SyncGroup[Any], float]]) -> None:
        group, received = items[0]
        try:
            frame = decode_frame(group)
        except (ImageError, ValueError) as err:
            self.stats.inc("frames.bad")
            self.warn_throttled("bad_frame", f"bad frame at {group.stamp_ns} ns: {err}")
            return
        count_frame_problems(self, frame)
        camera_frame = self.camera_frame or frame.frame_id
        report = self._identity(frame)
        known = self.tracks.ids()
        ids = sorted((set(frame.object_ids()) | known) - {0})
        ids = [i for i in ids if not self.objects_wanted or i in self.objects_wanted]
        T_wc = self._camera_pose(frame, camera_frame)
        with self._lock:
            capture = frame.stamp_ns in self._capture
            self._capture.discard(frame.stamp_ns)
        with self._lock:
            swapped = {i: report is not None and self.gate.swapped(i) for i in ids}

        def track(object_id: int) -> ObjectState:
            return self._track(object_id, frame, camera_frame, T_wc, capture=capture, swapped=swapped[object_id])

        states = self.threads.map(track, ids)
        transforms = [cv.transform_stamped_from_matrix(cv.matrix_from_pose(s.pose.pose), frame.stamp_ns, camera_frame,
                                                       s.object_frame_id)
                      for s in states if s.tracking_state == ObjectState.TRACKING_OK and self.publish_tf]
        self.publish(self.objects_pub, ObjectArray(header=cv.header(frame.stamp_ns, camera_frame), objects=states))
        if transforms:
            self.publish(self.tf_pub, TFMessage(transforms=transforms))
        # Built only for a reader (rviz, a grasp pipeline): 1-3 ms of message building per frame otherwise.
        if self.markers_pub.get_subscription_count():
            self.publish(self.markers_pub, messages.markers(states, frame.stamp_ns, camera_frame))
        if self.detections_pub.get_subscription_count():
            self.publish(self.detections_pub, detections_from_states(states, cv.header(frame.stamp_ns, camera_frame)))
        self.stats.inc("frames.tracked")
        self.stats.timing("frame_latency", time.perf_counter() - received)

    def _identity(self, frame: RgbdFrame) -> GateReport | None:
        """Evict objects unseen for ``session.identity.evict_after_s``; bring back the ones that return."""
        if frame.labels is None:
            return None
        with self._lock:
            report = self.gate.observe(frame.stamp_ns, frame.labels)
        for object_id in report.evicted:
            if self.tracks.pop(object_id):
                self.stats.inc("objects.evicted")
                self._evicted.add(object_id)
        # Only evicted objects come back this way (a model still being set up is not "returned").
        for object_id in set(frame.object_ids()) & self._evicted:
            self._evicted.discard(object_id)
            record = self._records.get(object_id)
            if record is not None:
                self._set_model(record)
                self.stats.inc("objects.returned")
        self.stats.inc("objects.id_swaps", len(report.swaps))
        return report

    def _anchor_world(self, track: ObjectTrack, T_wc: FloatArray | None, camera_frame: str) -> None:
        """Anchor the object in the world once, by the camera's TF pose at the first view."""
        stage = track.stage
        if stage.T_world_object is None and T_wc is not None and self.tf is not None:
            stamp_ns = self.tracks.first_view_stamp(stage.object_id)
            if stamp_ns is not None:
                try:
                    stage.anchor_world(self.tf.lookup(self.world_frame, camera_frame, stamp_ns))
                except TransformError as err:
                    self.stats.inc(f"tf.first_view_{err.reason}")

    def _track(self, object_id: int, frame: RgbdFrame, camera_frame: str, T_wc: FloatArray | None, *,
               capture: bool, swapped: bool = False) -> ObjectState:
        track = self.tracks.get(object_id)
        if track is None and self.provisional_tracking and not self.per_frame:
            track = self.threads.provisional(object_id, frame)
        if track is None or track.busy_relocating:
            self.stats.inc("track.state.relocalizing_in_background" if track else "track.state.no_model")
            return messages.object_state(
                object_id, stamp_ns=frame.stamp_ns, camera_frame=camera_frame,
                state=ObjectState.TRACKING_INITIALIZING if track is None else ObjectState.TRACKING_RELOCALIZING,
                T_camera_object=None, covariance=None, confidence=0.0,
                model_version=0 if track is None else track.stage.version, num_keyframes=0, bbox=None)
        with track.lock:
            mask = frame.labels == object_id if frame.labels is not None else np.zeros(frame.depth.shape, bool)
            T_wc_used = T_wc if self.tf_mode != "none" else None
            self._anchor_world(track, T_wc_used, camera_frame)
            t0 = time.perf_counter()
            outcome = self._estimate(track, frame, mask, T_wc_used, capture=capture)
            self.stats.timing("track", time.perf_counter() - t0)
        result = outcome.result
        self.stats.inc(f"track.state.{result.state.name.lower()}")
        if outcome.candidate is not None and swapped:  # an id swap: this frame may show the other object
            self.stats.inc("keyframes.withheld_id_swap")
        elif outcome.candidate is not None:
            self.publish(self.candidates_pub, messages.candidate_to_msg(outcome.candidate, camera_frame))
            self.stats.inc("keyframes.candidates")
        T = result.T_camera_object
        num_keyframes = self.tracks.num_keyframes(object_id)
        state = messages.object_state(
            object_id, stamp_ns=frame.stamp_ns, camera_frame=camera_frame, state=int(result.state), T_camera_object=T,
            covariance=pose_covariance(result), confidence=result.score, model_version=track.stage.version,
            num_keyframes=num_keyframes, bbox=track.bbox, T_world_camera=T_wc, world_frame=self.world_frame)
        if T is not None:
            self.publish(self._pose_pub(object_id), state.pose)
        return state

    def _estimate(self, track: ObjectTrack, frame: RgbdFrame, mask: np.ndarray, T_wc: FloatArray | None, *,
                  capture: bool) -> TrackOutcome:
        """The stage's call for this frame (under the track lock), with a relocalization round trip.

        ``T_wc``: the camera's TF pose where TF is used; the stage makes the object's guess from it.
        """
        stage = track.stage
        if self.per_frame:
            return TrackOutcome(stage.register(frame, mask))
        guess = None if T_wc is None or self.tf_mode != "exact" else stage.world_guess(T_wc)
        if guess is not None:
            return stage.at_pose(frame, mask, guess, force_keyframe=capture)
        sigma = self.tf_rotation_sigma_deg if T_wc is not None and self.tf_rotation_sigma_deg >= 0 else None
        outcome = stage.track(frame, mask, T_world_camera=T_wc, guess_rotation_sigma_deg=sigma, force_keyframe=capture,
                              defer_registration=self.threads.defer_registrations)
        if outcome.result.state == TrackingState.RELOCALIZING and self.threads.defer_registrations:
            self.threads.relocate(track, frame, mask, self._relocated)
            self.stats.inc("relocalization.background")
            return outcome
        if not self._request(track, frame, outcome.request):
            return TrackOutcome(outcome.result) if outcome.request is not None else outcome
        key = (stage.object_id, frame.stamp_ns)
        with self._lock:
            self._lock.wait_for(lambda: key in self._answers, timeout=self.reloc_wait_s)
            answer = self._answers.pop(key, None)
        if answer is None:
            return outcome
        self.stats.inc("relocalization.applied")
        return stage.apply_relocalization(answer, frame, mask, outcome.result)

    def _relocated(self, track: ObjectTrack, frame: RgbdFrame, outcome: TrackOutcome) -> None:
        """A background registration's answer (the next frame tracks from it); a lost one asks the backend."""
        self.stats.inc(f"relocalization.background_{outcome.result.state.name.lower()}")
        if outcome.result.state == TrackingState.OK and not outcome.result.registered:
            self.stats.inc("relocalization.recalled")  # a remembered view, no global registration
        self._request(track, frame, outcome.request)

    def _request(self, track: ObjectTrack, frame: RgbdFrame, request: RelocalizationRequest | None) -> bool:
        """Ask the backend to relocalize (at most once per ``relocalization_period_s``); True if asked."""
        if request is None or frame.stamp_ns - track.last_request_ns < self.request_interval_ns:
            return False
        track.last_request_ns = frame.stamp_ns
        self.publish(self.requests_pub, messages.request_to_msg(request, frame.frame_id))
        self.stats.inc("relocalization.requests")
        return True

    def _pose_pub(self, object_id: int) -> Any:  # noqa: ANN401
        if object_id not in self.pose_pubs:
            self.pose_pubs[object_id] = self.create_publisher(PoseStamped, f"unpose/object_{object_id}/pose",
                                                              reliable_qos(10))
        return self.pose_pubs[object_id]

    def destroy_node(self) -> None:
        """Stop the frame worker (base class), then the threads that tracked its objects."""
        super().destroy_node()
        self.threads.shutdown()

    def snapshot(self) -> dict[str, Any]:
        """Stats plus each object's tracking state and model version."""
        snap = super().snapshot()
        snap["objects"] = {str(i): {"state": t.stage.state.name, "model_version": t.stage.version}
                           for i, t in self.tracks.items()}
        return snap


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m unpose_ros.nodes.tracking_node [--ros-args ...]``."""
    from unpose_ros.nodes.runner import run  # noqa: PLC0415

    return run(["tracking"], argv)


if __name__ == "__main__":
    sys.exit(main())
