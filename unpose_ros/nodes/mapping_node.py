"""mapping_node: keyframes and optimized keyframe poses -> one Gaussian field per object.

In (reliable, transient local): ``unpose/prior_views``, ``unpose/keyframes`` (first real keyframe),
``unpose/keyframe_poses`` (backend); ``unpose/keyframe_candidates`` (tracking) are kept in a bounded
buffer and mapped once the backend accepts them (their id appears in KeyframePoses).
Out (transient local, every object's latest kept): ``unpose/gaussian_fields`` (GaussianField) and
``unpose/completed_clouds`` (PointCloud2 of the opaque Gaussians' centres, in ``unpose/object_<id>``).
With ``model_dir`` set, every published model is saved there and reloaded on restart.
Core calls: :class:`unpose_core.gaussians.mapping.Mapper` as ``ObjectSession`` drives it.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from sensor_msgs.msg import PointCloud2
from unpose_msgs.msg import GaussianField as GaussianFieldMsg
from unpose_msgs.msg import Keyframe as KeyframeMsg
from unpose_msgs.msg import KeyframePoses, PriorViews

from unpose_core.errors import UnposeError
from unpose_core.session import SessionConfig
from unpose_ros import conversions as cv
from unpose_ros.nodes import messages
from unpose_ros.nodes.base import KeyedLatch, UnposeNode, latched_qos, reliable_qos
from unpose_ros.nodes.model_store import ModelMeta, ModelStore

if TYPE_CHECKING:
    from collections.abc import Sequence

    from unpose_core.gaussians.mapping import Mapper


@dataclass
class ObjectMap:
    """Mapping state of one object."""

    mapper: Mapper
    version: int = 0
    ids: dict[int, int] = field(default_factory=dict)
    """Message keyframe id -> mapper keyframe id (only keyframes added in this process)."""
    known: set[int] = field(default_factory=set)
    """Every keyframe id in the model (also those restored from disk, whose images are gone)."""
    candidates: OrderedDict[int, KeyframeMsg] = field(default_factory=OrderedDict)
    stamp_ns: int = 0


class MappingNode(UnposeNode):
    """Owns the objects' mappers; one worker coalesces keyframe events into optimizations."""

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
        self._waiting: dict[int, list[KeyframeMsg]] = {}
        self.field_pub = KeyedLatch(self, GaussianFieldMsg, "unpose/gaussian_fields", depth)
        self.cloud_pub = KeyedLatch(self, PointCloud2, "unpose/completed_clouds", depth)
        self.worker = self.make_worker("mapping", self._handle, capacity=self.param("queue_size", 64), batch=True)
        self._restore()
        self.create_subscription(PriorViews, "unpose/prior_views", lambda m: self.worker.submit(("views", m)),
                                 latched_qos(depth))
        self.create_subscription(KeyframeMsg, "unpose/keyframes", lambda m: self.worker.submit(("keyframe", m)),
                                 latched_qos(depth))
        self.create_subscription(KeyframeMsg, "unpose/keyframe_candidates",
                                 lambda m: self.worker.submit(("candidate", m)), reliable_qos(10))
        self.create_subscription(KeyframePoses, "unpose/keyframe_poses", lambda m: self.worker.submit(("poses", m)),
                                 latched_qos(depth))

    # --- persistence ------------------------------------------------------------------------------
    def _restore(self) -> None:
        if self.store is None:
            return
        models, problems = self.store.load_all()
        for problem in problems:
            self.stats.inc("models.load_errors")
            self.get_logger().error(f"cannot reload a model: {problem}")
        for object_id, stored in models.items():
            mapper = self._mapping_config().setup(stored.field)
            self.objects[object_id] = ObjectMap(mapper, stored.meta.version, known=set(stored.meta.keyframe_ids),
                                                stamp_ns=stored.meta.stamp_ns)
            self._publish(object_id, bump=False)
            self.stats.inc("models.reloaded")
            self.get_logger().info(f"object {object_id}: reloaded model v{stored.meta.version} "
                                   f"({stored.field.num} Gaussians) from {self.store.object_dir(object_id)}")

    def _mapping_config(self) -> Any:  # noqa: ANN401
        return dataclasses.replace(self.config.mapping, seed=self.config.seed)

    # --- events -----------------------------------------------------------------------------------
    def _handle(self, events: list[tuple[str, Any]]) -> None:
        fresh: set[int] = set()
        changed: set[int] = set()
        for kind, msg in events:
            try:
                if kind == "views":  # the prior's views complete a new model: it gets the initial steps
                    added = self._add(list(msg.views), fresh)
                    fresh |= added
                    changed |= added
                elif kind == "keyframe":
                    changed |= self._add([msg], fresh)
                elif kind == "candidate":
                    self._buffer(msg)
                else:
                    changed |= self._apply_poses(msg, fresh)
            except (UnposeError, ValueError) as err:
                self.stats.inc("keyframes.bad")
                self.get_logger().warning(f"{kind} of object {msg.object_id} rejected: {err}")
        for object_id in sorted(changed):
            obj = self.objects[object_id]
            t0 = time.perf_counter()
            iterations = self.config.init_iterations if object_id in fresh else self.config.keyframe_iterations
            stats = obj.mapper.optimize(iterations, None if object_id in fresh else self.config.keyframe_window)
            self.stats.timing("optimize", time.perf_counter() - t0)
            self._publish(object_id, bump=True)
            self.get_logger().info(f"object {object_id}: model v{obj.version}, {stats.num_gaussians} Gaussians, "
                                   f"{len(obj.known)} keyframes, {iterations} steps in {stats.seconds:.2f} s")

    def _add(self, msgs: list[KeyframeMsg], fresh: set[int]) -> set[int]:
        changed = set()
        for msg in msgs:
            object_id, kf_id = int(msg.object_id), int(msg.keyframe_id)
            obj = self.objects.get(object_id)
            if obj is not None and kf_id in obj.known:
                self.stats.inc("keyframes.duplicate")
                continue
            kf = messages.keyframe_from_msg(msg)
            if obj is None and kf.is_virtual:
                # The real first keyframe starts the field (as ObjectSession does); topics are not ordered.
                self._waiting.setdefault(object_id, []).append(msg)
                self.stats.inc("keyframes.waiting_for_first_real")
                continue
            if obj is None:
                self.objects[object_id] = obj = ObjectMap(self._mapping_config().setup())
                fresh.add(object_id)
            obj.ids[kf_id] = obj.mapper.add_keyframe(kf)
            obj.known.add(kf_id)
            obj.stamp_ns = max(obj.stamp_ns, cv.stamp_to_ns(msg.header.stamp))
            self.stats.inc("keyframes.virtual" if kf.is_virtual else "keyframes.real")
            changed.add(object_id)
            if object_id in self._waiting:
                changed |= self._add(self._waiting.pop(object_id), fresh)
        return changed

    def _buffer(self, msg: KeyframeMsg) -> None:
        obj = self.objects.get(int(msg.object_id))
        if obj is None:
            self.stats.inc("candidates.unknown_object")
            return
        obj.candidates[int(msg.keyframe_id)] = msg
        while len(obj.candidates) > self.max_candidates:
            obj.candidates.popitem(last=False)
            self.stats.inc("candidates.dropped")

    def _apply_poses(self, msg: KeyframePoses, fresh: set[int]) -> set[int]:
        object_id = int(msg.object_id)
        obj = self.objects.get(object_id)
        if obj is None:
            return set()
        poses = messages.keyframe_poses_from_msg(msg)
        changed = set()
        for kf_id, T in poses.items():
            if kf_id in obj.known or kf_id not in obj.candidates:
                continue
            candidate = obj.candidates.pop(kf_id)
            candidate.pose_object_camera = cv.pose_from_matrix(T)
            changed |= self._add([candidate], fresh)
        # Only keyframes with images in this process can move; restored ones are baked into the field.
        update = {obj.ids[k]: T for k, T in poses.items() if k in obj.ids}
        if update:
            obj.mapper.update_keyframe_poses(update)
            self.stats.inc("poses.updates")
        return changed

    # --- output -----------------------------------------------------------------------------------
    def _publish(self, object_id: int, *, bump: bool) -> None:
        obj = self.objects[object_id]
        if bump:
            obj.version += 1
        gaussian_field = obj.mapper.field
        self.field_pub.publish(object_id, messages.field_to_msg(
            gaussian_field.to_arrays(), object_id=object_id, version=obj.version, stamp_ns=obj.stamp_ns))
        points, colors = gaussian_field.point_cloud(self.min_opacity)
        self.cloud_pub.publish(object_id, cv.point_cloud2(points, obj.stamp_ns, messages.object_frame(object_id),
                                                          rgb=colors))
        if self.store is not None and bump:
            t0 = time.perf_counter()
            self.store.save(ModelMeta(object_id, obj.version, sorted(obj.known), obj.stamp_ns), gaussian_field)
            self.stats.timing("save", time.perf_counter() - t0)
        self.stats.inc("models.published")

    def snapshot(self) -> dict[str, Any]:
        """Stats plus each object's model version and size."""
        snap = super().snapshot()
        snap["objects"] = {str(i): {"version": o.version, "gaussians": o.mapper.field.num, "keyframes": len(o.known)}
                           for i, o in list(self.objects.items())}
        return snap


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m unpose_ros.nodes.mapping_node [--ros-args ...]``."""
    from unpose_ros.nodes.runner import run  # noqa: PLC0415

    return run(["mapping"], argv)


if __name__ == "__main__":
    sys.exit(main())
