"""mapping_node: hosts one :class:`unpose_core.pipeline.MappingStage` per object.

In (reliable, transient local): ``unpose/keyframes`` (the first real view, id 0) and
``unpose/prior_views`` (its prior views): once both have arrived the stage starts the model;
``unpose/keyframe_candidates`` (tracking; kept in a bounded buffer) and ``unpose/keyframe_poses``
(the backend): a candidate is fused once the backend accepted it (its id appears there), at the
backend's pose, and the other real keyframes move to theirs. Out (transient local, every object's
latest kept): ``unpose/gaussian_fields`` (GaussianField with per-Gaussian trust) and
``unpose/completed_clouds`` (PointCloud2 of the opaque Gaussians' centres, in ``unpose/object_<id>``).
With ``model_dir`` set, every published model is saved there and reloaded on restart; a failed save
is logged, counted and retried, and the model stays in memory and published.
"""

from __future__ import annotations

import dataclasses
import sys
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from sensor_msgs.msg import PointCloud2
from std_msgs.msg import UInt32
from unpose_msgs.msg import GaussianField as GaussianFieldMsg
from unpose_msgs.msg import Keyframe as KeyframeMsg
from unpose_msgs.msg import KeyframePoses, PriorViews

from unpose_core.errors import UnposeError
from unpose_core.pipeline import InitialKeyframes, MappingStage, SessionConfig
from unpose_ros import conversions as cv
from unpose_ros.nodes import messages
from unpose_ros.nodes.base import KeyedLatch, UnposeNode, latched_qos, reliable_qos
from unpose_ros.nodes.model_store import ModelMeta, ModelStore

if TYPE_CHECKING:
    from collections.abc import Sequence

    from unpose_core.gaussians.keyframe import Keyframe
    from unpose_core.pipeline.records import KeyframePosesRecord


@dataclass
class PendingStart:
    """An object's first view and prior views as they arrive (topics are not ordered)."""

    real: Keyframe | None = None
    virtual: tuple[Keyframe, ...] | None = None
    stamp_ns: int = 0


@dataclass
class ObjectMap:
    """One object's stage and its candidates waiting for the backend."""

    stage: MappingStage
    candidates: OrderedDict[int, Keyframe] = field(default_factory=OrderedDict)
    poses: KeyframePosesRecord | None = None
    """The latest poses from the backend."""


class MappingNode(UnposeNode):
    """Owns the objects' mapping stages; one worker coalesces events into stage calls."""

    def __init__(self, **kwargs: Any) -> None:  # noqa: ANN401
        """Declare parameters, reload models from ``model_dir``, subscribe."""
        super().__init__("unpose_mapping", **kwargs)
        self.config = self.declare_config("session", SessionConfig())
        window = self.param("keyframe_window", 0, "keyframes each update cycles over; 0 = all")
        self.config = dataclasses.replace(self.config, keyframe_window=window or None)
        self.min_opacity = self.param("cloud_min_opacity", self.config.model_min_opacity,
                                      "Gaussians at least this opaque make the completed cloud")
        self.max_candidates = self.param("candidate_buffer", 16, "candidate keyframes kept per object")
        model_dir = self.param("model_dir", "", "save models here and reload them on restart; empty = off")
        self.store = ModelStore(model_dir) if model_dir else None
        depth = self.param("history_depth", 32, "transient-local history of the model topics")
        self.objects: dict[int, ObjectMap] = {}
        self._pending: dict[int, PendingStart] = {}
        self._stopping = threading.Event()
        self.field_pub = KeyedLatch(self, GaussianFieldMsg, "unpose/gaussian_fields", depth)
        self.cloud_pub = KeyedLatch(self, PointCloud2, "unpose/completed_clouds", depth)
        # Only candidates may be dropped: views, first keyframes, poses and refine requests are an object's state.
        self.worker = self.make_worker("mapping", self._handle, capacity=self.param("queue_size", 64), batch=True,
                                       droppable=lambda event: event[0] == "candidate")
        self._restore()
        self.create_subscription(PriorViews, "unpose/prior_views", lambda m: self.worker.submit(("views", m)),
                                 latched_qos(depth))
        self.create_subscription(KeyframeMsg, "unpose/keyframes", lambda m: self.worker.submit(("first", m)),
                                 latched_qos(depth))
        self.create_subscription(KeyframeMsg, "unpose/keyframe_candidates",
                                 lambda m: self.worker.submit(("candidate", m)), reliable_qos(10))
        self.create_subscription(KeyframePoses, "unpose/keyframe_poses", lambda m: self.worker.submit(("poses", m)),
                                 latched_qos(depth))
        # Extra steps when the robot pauses (or a benchmark's final pass): N steps per real keyframe.
        self.create_subscription(UInt32, "unpose/refine_models", lambda m: self.worker.submit(("refine", m)),
                                 reliable_qos(10))

    # --- persistence ------------------------------------------------------------------------------
    def _restore(self) -> None:
        if self.store is None:
            return
        models, problems = self.store.load_all()
        for problem in problems:
            self.stats.inc("models.load_errors")
            self.get_logger().error(f"cannot reload a model: {problem}")
        for object_id, stored in models.items():
            mapper = self.config.mapping.setup(stored.field)
            stage = MappingStage(self.config, object_id, mapper, version=stored.meta.version,
                                 keyframe_ids=tuple(stored.meta.keyframe_ids))
            stage.stamp_ns = stored.meta.stamp_ns
            self.objects[object_id] = ObjectMap(stage)
            self._publish(object_id, save=False)
            self.stats.inc("models.reloaded")
            self.get_logger().info(f"object {object_id}: reloaded model v{stored.meta.version} "
                                   f"({stored.field.num} Gaussians) from {self.store.object_dir(object_id)}")

    def _retry_saves(self) -> None:
        if self.store is None:
            return
        for outcome in self.store.retry_pending():
            self.stats.inc("models.saved_on_retry" if outcome.ok else "models.save_failed")

    # --- events -----------------------------------------------------------------------------------
    def _handle(self, events: list[tuple[str, Any]]) -> None:
        changed: set[int] = set()
        settle: set[int] = set()
        for kind, msg in events:
            try:
                self._take(kind, msg, changed, settle)
            except (UnposeError, ValueError) as err:
                self.stats.inc("keyframes.bad")
                self.get_logger().warning(f"{kind} of object {getattr(msg, 'object_id', msg)} rejected: {err}")
        for object_id in sorted(self._pending):
            if self._start(object_id):
                changed.discard(object_id)
        for object_id in sorted(changed):
            self._integrate(object_id)
        # After new objects' first models and keyframes: the initial steps a rough first model left over.
        for object_id in sorted(settle):
            self._settle(object_id)
        self._retry_saves()

    def _take(self, kind: str, msg: Any, changed: set[int], settle: set[int]) -> None:  # noqa: ANN401
        """One event: buffer it, or note which objects have work (done once per batch)."""
        if kind == "first":
            self._pending.setdefault(int(msg.object_id), PendingStart()).real = messages.keyframe_from_msg(msg)
            self._pending[int(msg.object_id)].stamp_ns = cv.stamp_to_ns(msg.header.stamp)
        elif kind == "views":
            self._pending.setdefault(int(msg.object_id), PendingStart()).virtual = tuple(
                messages.keyframe_from_msg(v) for v in msg.views)
        elif kind == "candidate":
            self._buffer(msg)
        elif kind == "refine":
            self._refine(int(msg.data))
        elif kind == "settle":
            settle.add(int(msg))
        else:
            record = messages.poses_record_from_msg(msg)
            obj = self.objects.get(record.object_id)
            if obj is not None:
                obj.poses = record
                changed.add(record.object_id)

    def _start(self, object_id: int) -> bool:
        pending = self._pending[object_id]
        if pending.real is None or pending.virtual is None:
            return False
        del self._pending[object_id]
        if object_id in self.objects:
            self.stats.inc("keyframes.duplicate")
            return False
        stage = MappingStage(self.config, object_id)
        initial = InitialKeyframes(True, "", pending.real, pending.virtual, None, pending.real.T_object_camera)
        t0 = time.perf_counter()
        try:
            stage.start(initial, pending.stamp_ns, should_stop=self._stopping.is_set)
        except (UnposeError, ValueError) as err:
            self.stats.inc("objects.start_failed")
            self.get_logger().warning(f"object {object_id}: cannot start a model: {err}")
            return False
        self.stats.timing("optimize", time.perf_counter() - t0)
        self.stats.inc("keyframes.real")
        self.stats.inc("keyframes.virtual", len(pending.virtual))
        self.objects[object_id] = ObjectMap(stage)
        self._publish(object_id, save=True)
        if stage.owed_iterations:
            self.worker.submit(("settle", object_id))
        return True

    def _settle(self, object_id: int) -> None:
        obj = self.objects.get(object_id)
        t0 = time.perf_counter()
        if obj is None or not obj.stage.settle(should_stop=self._stopping.is_set):
            return
        self.stats.timing("settle", time.perf_counter() - t0)
        self._publish(object_id, save=True)

    def _refine(self, steps_per_keyframe: int) -> None:
        for object_id, obj in sorted(self.objects.items()):
            obj.stage.refine(steps_per_keyframe * max(len(obj.stage.real_keyframes), 1))
            self._publish(object_id, save=True)
        self.stats.inc("models.refined")

    def _buffer(self, msg: KeyframeMsg) -> None:
        obj = self.objects.get(int(msg.object_id))
        if obj is None:
            self.stats.inc("candidates.unknown_object")
            return
        obj.candidates[int(msg.keyframe_id)] = messages.keyframe_from_msg(msg)
        while len(obj.candidates) > self.max_candidates:
            obj.candidates.popitem(last=False)
            self.stats.inc("candidates.dropped")

    def _integrate(self, object_id: int) -> None:
        obj = self.objects[object_id]
        if obj.poses is None:
            return
        accepted = {k: kf for k, kf in obj.candidates.items() if k in obj.poses.poses and k not in obj.stage.known}
        t0 = time.perf_counter()
        if not obj.stage.integrate(obj.poses, accepted, should_stop=self._stopping.is_set):
            return
        for k in accepted:
            obj.candidates.pop(k, None)
        self.stats.inc("keyframes.real", len(accepted))
        self.stats.inc("poses.updates")
        self.stats.timing("optimize", time.perf_counter() - t0)
        self._publish(object_id, save=True)

    # --- output -----------------------------------------------------------------------------------
    def _publish(self, object_id: int, *, save: bool) -> None:
        stage = self.objects[object_id].stage
        record = stage.record()
        self.field_pub.publish(object_id, messages.model_to_msg(record))
        points, colors = stage.field.point_cloud(self.min_opacity)
        self.cloud_pub.publish(object_id, cv.point_cloud2(points, record.stamp_ns, messages.object_frame(object_id),
                                                          rgb=colors))
        self.stats.inc("models.published")
        self.get_logger().info(f"object {object_id}: model v{record.version}, {stage.field.num} Gaussians, "
                               f"{len(stage.known)} keyframes")
        if self.store is not None and save:
            t0 = time.perf_counter()
            outcome = self.store.save(ModelMeta(object_id, record.version, sorted(stage.known), record.stamp_ns),
                                      stage.field)
            self.stats.timing("save", time.perf_counter() - t0)
            if not outcome.ok:
                self.stats.inc("models.save_failed")
                self.get_logger().error(f"object {object_id}: model v{record.version} not saved to {outcome.path}: "
                                        f"{outcome.error} (kept in memory and published; retried)")

    def cancel_work(self) -> None:
        """Shutdown: a running optimisation stops at its next step (the last finished model is saved)."""
        self._stopping.set()
        super().cancel_work()

    def snapshot(self) -> dict[str, Any]:
        """Stats plus each object's model version and size."""
        snap = super().snapshot()
        snap["objects"] = {str(i): {"version": o.stage.version, "gaussians": o.stage.field.num,
                                    "keyframes": len(o.stage.known), "owed_iterations": o.stage.owed_iterations}
                           for i, o in list(self.objects.items())}
        return snap


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m unpose_ros.nodes.mapping_node [--ros-args ...]``."""
    from unpose_ros.nodes.runner import run  # noqa: PLC0415

    return run(["mapping"], argv)


if __name__ == "__main__":
    sys.exit(main())
