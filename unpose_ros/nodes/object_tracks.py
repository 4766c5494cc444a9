"""The tracking node's objects: one tracking stage per object, each behind its own lock.

A frame's objects are tracked in parallel, and a model swap or a background registration holds up
its own object only. A new object is tracked against its first view's surface (a provisional model,
version 0) until its first real model comes; the swap carries the pose over through the model's first
view (:mod:`unpose_core.pipeline.provisional`).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from unpose_core.pipeline import SessionConfig, TrackingStage
from unpose_core.pipeline.records import FIRST_KEYFRAME_ID, KeyframePosesRecord, ModelRecord
from unpose_core.pipeline.tracking_stage import prepared_tracking_model
from unpose_core.tracking import TrackingState, TrackResult
from unpose_ros.nodes import messages

if TYPE_CHECKING:
    from collections.abc import Callable
    from concurrent.futures import Future

    from unpose_core.interfaces import FloatArray, RgbdFrame
    from unpose_core.tracking.symmetry import Symmetry


@dataclass
class ObjectTrack:
    """One object's stage and what the node keeps beside it."""

    stage: TrackingStage
    bbox: tuple[FloatArray, FloatArray]
    last_request_ns: int = -(1 << 62)
    lock: threading.Lock = field(default_factory=threading.Lock)
    """Held while the stage runs or changes (frame threads vs. model and keyframe-pose callbacks)."""
    relocating: Future[None] | None = None
    """A global registration running in the background; frames meanwhile say RELOCALIZING."""

    @property
    def busy_relocating(self) -> bool:
        """True while a background registration runs."""
        return self.relocating is not None and not self.relocating.done()


def pose_covariance(result: TrackResult) -> FloatArray:
    """The tracker's 6x6 covariance (x y z rx ry rz); a frame without one gets 1 m^2 and pi^2 rad^2."""
    if result.covariance is not None and result.state == TrackingState.OK:
        return result.covariance
    return np.diag([1.0] * 3 + [math.pi ** 2] * 3)


class ObjectTracks:
    """Object id -> :class:`ObjectTrack`, with the keyframe poses the stages compare with."""

    def __init__(self, config: SessionConfig, on_symmetry: Callable[[int, int, Symmetry], None]) -> None:
        """``on_symmetry(object_id, version, symmetry)`` runs before any pose is tracked against a version."""
        self.config = config
        self._on_symmetry = on_symmetry
        self._tracks: dict[int, ObjectTrack] = {}
        self._lock = threading.Lock()
        """Guards the dict (each stage has its own lock)."""
        self._model_lock = threading.Lock()
        """Model swaps one at a time (a model message vs. an evicted object coming back)."""
        self.keyframe_poses: dict[int, KeyframePosesRecord] = {}

    def get(self, object_id: int) -> ObjectTrack | None:
        """The object's track, if it has one."""
        with self._lock:
            return self._tracks.get(object_id)

    def ids(self) -> set[int]:
        """Objects with a track."""
        with self._lock:
            return set(self._tracks)

    def items(self) -> list[tuple[int, ObjectTrack]]:
        """A snapshot of (id, track)."""
        with self._lock:
            return list(self._tracks.items())

    def tracks(self) -> list[ObjectTrack]:
        """A snapshot of the tracks."""
        with self._lock:
            return list(self._tracks.values())

    def pop(self, object_id: int) -> bool:
        """Forget the object's track; True if it had one."""
        with self._lock:
            return self._tracks.pop(object_id, None) is not None

    def num_keyframes(self, object_id: int) -> int:
        """Keyframes in the object's latest pose graph."""
        poses = self.keyframe_poses.get(object_id)
        return 0 if poses is None else len(poses.poses)

    def swap_model(self, record: ModelRecord) -> int | None:
        """Make ``record`` the object's model; returns its surface point count, None when not newer.

        Raises UnposeError (TrackingError) for an unusable model.
        """
        with self._model_lock:
            track = self.get(record.object_id)
            stage = track.stage if track is not None else TrackingStage(self.config, record.object_id)
            if record.version <= stage.version and stage.ready:
                return None
            # Built outside the stage's lock (points, closest-point tables): frames keep being tracked meanwhile.
            built = prepared_tracking_model(record, self.config)
            poses = self.keyframe_poses.get(record.object_id)
            first = None if poses is None else poses.poses.get(FIRST_KEYFRAME_ID)
            if track is None:  # a new stage: nobody else sees it before it is in the dict
                stage.set_model(record, built)
                if poses is not None:
                    stage.set_keyframe_poses(poses)
                if first is not None:  # start from the first view's pose; re-registers if it moved
                    stage.reset(np.linalg.inv(first))
                self._on_symmetry(record.object_id, record.version, stage.symmetry)
                with self._lock:
                    self._tracks[record.object_id] = ObjectTrack(stage, messages.bbox_of(built[0].points))
                return len(built[0].points)
            first_view = None if first is None or poses is None else (poses.stamp_ns, first)
            with track.lock:
                if not stage.set_model(record, built, first_view=first_view):
                    return None
                track.bbox = messages.bbox_of(built[0].points)
                self._on_symmetry(record.object_id, record.version, stage.symmetry)
            return len(built[0].points)

    def start_provisional(self, object_id: int, frame: RgbdFrame) -> ObjectTrack | None:
        """Track the first view's own surface (model version 0) until the object's first model comes."""
        if frame.labels is None:
            return None
        stage = TrackingStage(self.config, object_id)
        if not stage.start_provisional(frame, frame.labels == object_id) or stage.model is None:
            return None
        track = ObjectTrack(stage, messages.bbox_of(stage.model.points))
        with self._lock:
            if object_id in self._tracks:  # the real model came meanwhile: it wins
                return self._tracks[object_id]
            self._tracks[object_id] = track
        self._on_symmetry(object_id, stage.version, stage.symmetry)
        return track

    def set_keyframe_poses(self, record: KeyframePosesRecord) -> None:
        """The object's latest pose graph (the keyframe policy's reference views, the first view's pose)."""
        self.keyframe_poses[record.object_id] = record
        track = self.get(record.object_id)
        if track is not None:
            with track.lock:
                track.stage.set_keyframe_poses(record)

    def reset_motion(self) -> None:
        """Every stage forgets its motion, keeping its pose (the stamps went back in time)."""
        for track in self.tracks():
            with track.lock:
                track.stage.reset(track.stage.tracker.T_camera_object if track.stage.tracker else None)

    def first_view_stamp(self, object_id: int) -> int | None:
        """Stamp of the object's first view, once its pose graph is known."""
        poses = self.keyframe_poses.get(object_id)
        return None if poses is None or FIRST_KEYFRAME_ID not in poses.poses else poses.stamp_ns
