"""backend_node: keyframes -> optimized keyframe poses (pose graph) and relocalization hints.

In (reliable): ``unpose/prior_views`` and ``unpose/keyframes`` (transient local), ``unpose/keyframe_candidates``
and ``unpose/relocalization_requests`` (tracking). Out: ``unpose/keyframe_poses`` (KeyframePoses, transient
local, every object's latest kept; an accepted candidate appears there, which is how mapping learns to
fuse it) and ``unpose/relocalization`` (ObjectArray of pose hints).

Every core call goes through :class:`BackendAdapter`, one ``unpose_core.backend.Backend`` per object
(keyframe database with SIFT matches, GTSAM pose graph with the prior views and the first real
keyframe fixed, retrieval-based relocalization). Candidates are accepted up to ``max_keyframes`` per
object.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from unpose_msgs.msg import Keyframe as KeyframeMsg
from unpose_msgs.msg import KeyframePoses, ObjectArray, ObjectState, PriorViews

from unpose_core.backend import Backend, BackendConfig, BackendError, View
from unpose_core.errors import UnposeError
from unpose_ros import conversions as cv
from unpose_ros.nodes import messages
from unpose_ros.nodes.base import KeyedLatch, UnposeNode, latched_qos, reliable_qos

if TYPE_CHECKING:
    from collections.abc import Sequence

    from unpose_core.gaussians.mapping import Keyframe
    from unpose_core.interfaces import FloatArray


@dataclass
class ObjectGraph:
    """One object's backend and what the node reports about it."""

    backend: Backend
    fixed: set[int] = field(default_factory=set)
    version: int = 0

    @property
    def poses(self) -> dict[int, FloatArray]:
        """keyframe id -> current T_object_camera."""
        return self.backend.poses


class BackendAdapter:
    """The backend node's only door into the core (see the module docstring)."""

    def __init__(self, max_keyframes: int, config: BackendConfig | None = None) -> None:
        """Empty graphs."""
        self.max_keyframes = max_keyframes
        self.config = config or BackendConfig()
        self.graphs: dict[int, ObjectGraph] = {}

    def add_keyframe(self, object_id: int, keyframe_id: int, keyframe: Keyframe, *, candidate: bool) -> bool:
        """Offer a keyframe; True when it joins the graph (first views always, candidates if accepted)."""
        graph = self.graphs.get(object_id)
        if graph is None:
            graph = self.graphs[object_id] = ObjectGraph(self.config.setup())
        if keyframe_id in graph.backend.poses:
            return False
        real = [k for k in graph.poses if k not in graph.fixed or k == 0]
        if candidate and (0 not in graph.poses or len(real) >= self.max_keyframes):
            return False
        if keyframe.is_virtual:
            graph.backend.add_virtual_keyframes([keyframe], [keyframe_id])
            graph.fixed.add(keyframe_id)
        else:
            update = graph.backend.add_keyframe(keyframe, keyframe_id=keyframe_id)
            if not candidate:
                graph.fixed.add(update.keyframe_id)
        return True

    def optimize(self, object_id: int) -> dict[int, tuple[FloatArray, bool]]:
        """Optimized poses ``{id: (T_object_camera, fixed)}`` of one object's graph."""
        graph = self.graphs[object_id]
        result = graph.backend.optimize()
        graph.version += 1
        fixed = set(result.fixed) | graph.fixed
        return {k: (T, k in fixed) for k, T in result.poses.items()}

    def relocalize(self, object_id: int, keyframe: Keyframe) -> FloatArray | None:
        """``T_camera_object`` hint for a frame of a lost object, or None."""
        graph = self.graphs.get(object_id)
        if graph is None:
            return None
        try:
            result = graph.backend.relocalize(View.from_keyframe(keyframe))
        except BackendError:
            return None
        return None if result is None else result.T_camera_object


class BackendNode(UnposeNode):
    """Collects keyframes per object, republishes their optimized poses."""

    def __init__(self, **kwargs: Any) -> None:  # noqa: ANN401
        """Declare parameters, subscribe."""
        super().__init__("unpose_backend", **kwargs)
        self.backend = BackendAdapter(self.param("max_keyframes", 40, "keyframes per object graph"))
        depth = self.param("history_depth", 32, "transient-local history of keyframes and poses")
        self.poses_pub = KeyedLatch(self, KeyframePoses, "unpose/keyframe_poses", depth)
        self.reloc_pub = self.create_publisher(ObjectArray, "unpose/relocalization", reliable_qos(10))
        self.worker = self.make_worker("backend", self._handle, capacity=self.param("queue_size", 64), batch=True)
        self.create_subscription(PriorViews, "unpose/prior_views", lambda m: self.worker.submit(("views", m)),
                                 latched_qos(depth))
        self.create_subscription(KeyframeMsg, "unpose/keyframes", lambda m: self.worker.submit(("first", m)),
                                 latched_qos(depth))
        self.create_subscription(KeyframeMsg, "unpose/keyframe_candidates",
                                 lambda m: self.worker.submit(("candidate", m)), reliable_qos(10))
        self.create_subscription(KeyframeMsg, "unpose/relocalization_requests",
                                 lambda m: self.worker.submit(("lost", m)), reliable_qos(10))

    def _handle(self, events: list[tuple[str, Any]]) -> None:
        changed: dict[int, int] = {}
        for kind, msg in events:
            try:
                if kind == "lost":
                    self._relocalize(msg)
                    continue
                for kf_msg in msg.views if kind == "views" else [msg]:
                    kf = messages.keyframe_from_msg(kf_msg)
                    accepted = self.backend.add_keyframe(int(kf_msg.object_id), int(kf_msg.keyframe_id), kf,
                                                         candidate=kind == "candidate")
                    self.stats.inc(f"keyframes.{kind}.{'accepted' if accepted else 'rejected'}")
                    if accepted:
                        changed[int(kf_msg.object_id)] = cv.stamp_to_ns(kf_msg.header.stamp)
            except (UnposeError, ValueError) as err:
                self.stats.inc("keyframes.bad")
                self.get_logger().warning(f"{kind} keyframe of object {msg.object_id} rejected: {err}")
        for object_id, stamp_ns in sorted(changed.items()):
            t0 = time.perf_counter()
            poses = self.backend.optimize(object_id)
            self.stats.timing("optimize", time.perf_counter() - t0)
            version = self.backend.graphs[object_id].version
            self.poses_pub.publish(object_id, messages.keyframe_poses_to_msg(object_id, version, poses, stamp_ns))

    def _relocalize(self, msg: KeyframeMsg) -> None:
        object_id = int(msg.object_id)
        T = self.backend.relocalize(object_id, messages.keyframe_from_msg(msg))
        self.stats.inc("relocalization.requests")
        if T is None:
            return
        stamp = cv.stamp_to_ns(msg.header.stamp)
        state = messages.object_state(object_id, stamp_ns=stamp, camera_frame=msg.header.frame_id,
                                      state=ObjectState.TRACKING_RELOCALIZING, T_camera_object=T, covariance=None,
                                      confidence=0.0, model_version=0, num_keyframes=0, bbox=None)
        self.publish(self.reloc_pub, ObjectArray(header=cv.header(stamp, msg.header.frame_id), objects=[state]))
        self.stats.inc("relocalization.answered")

    def snapshot(self) -> dict[str, Any]:
        """Stats plus each object's graph size."""
        snap = super().snapshot()
        snap["objects"] = {str(i): {"keyframes": len(g.poses), "graph_version": g.version}
                           for i, g in list(self.backend.graphs.items())}
        return snap


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m unpose_ros.nodes.backend_node [--ros-args ...]``."""
    from unpose_ros.nodes.runner import run  # noqa: PLC0415

    return run(["backend"], argv)


if __name__ == "__main__":
    sys.exit(main())
