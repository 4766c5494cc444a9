"""backend_node: hosts one :class:`unpose_core.pipeline.BackendStage` per object.

In (reliable): ``unpose/keyframes`` and ``unpose/prior_views`` (transient local: the first view and
its prior views start an object's graph), ``unpose/gaussian_fields`` (transient local: the model
candidates are verified against), ``unpose/keyframe_candidates`` and
``unpose/relocalization_requests`` (tracking). Out: ``unpose/keyframe_poses`` (KeyframePoses,
transient local, every object's latest kept; an accepted candidate appears there, which is how
mapping learns to fuse it) and ``unpose/relocalization`` (ObjectArray of pose hints, each stamped
with its request's frame). Verdicts are counted by reason (``candidates.<reason>``) in ``~/stats``.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from unpose_msgs.msg import GaussianField as GaussianFieldMsg
from unpose_msgs.msg import Keyframe as KeyframeMsg
from unpose_msgs.msg import KeyframePoses, ObjectArray, ObjectState, PriorViews

from unpose_core.errors import UnposeError
from unpose_core.pipeline import BackendStage, InitialKeyframes, SessionConfig, tracking_model
from unpose_ros import conversions as cv
from unpose_ros.nodes import messages
from unpose_ros.nodes.base import KeyedLatch, UnposeNode, latched_qos, reliable_qos

if TYPE_CHECKING:
    from collections.abc import Sequence

    from unpose_core.gaussians.keyframe import Keyframe


@dataclass
class PendingGraph:
    """An object's first view and prior views as they arrive."""

    real: Keyframe | None = None
    virtual: tuple[Keyframe, ...] | None = None
    stamp_ns: int = 0


class BackendNode(UnposeNode):
    """Verifies candidates, optimises each object's pose graph, answers relocalization requests."""

    def __init__(self, **kwargs: Any) -> None:  # noqa: ANN401
        """Declare parameters, subscribe."""
        super().__init__("unpose_backend", **kwargs)
        self.config = self.declare_config("session", SessionConfig())
        depth = self.param("history_depth", 32, "transient-local history of keyframes and poses")
        self.stages: dict[int, BackendStage] = {}
        self._pending: dict[int, PendingGraph] = {}
        self._model_versions: dict[int, int] = {}
        self.poses_pub = KeyedLatch(self, KeyframePoses, "unpose/keyframe_poses", depth)
        self.reloc_pub = self.create_publisher(ObjectArray, "unpose/relocalization", reliable_qos(10))
        # Only candidates and relocalization requests may be dropped (the next ones follow); views, first
        # keyframes and models are an object's state.
        self.worker = self.make_worker("backend", self._handle, capacity=self.param("queue_size", 64), batch=True,
                                       droppable=lambda event: event[0] in ("candidate", "lost"))
        self.create_subscription(PriorViews, "unpose/prior_views", lambda m: self.worker.submit(("views", m)),
                                 latched_qos(depth))
        self.create_subscription(KeyframeMsg, "unpose/keyframes", lambda m: self.worker.submit(("first", m)),
                                 latched_qos(depth))
        self.create_subscription(GaussianFieldMsg, "unpose/gaussian_fields",
                                 lambda m: self.worker.submit(("model", m)), latched_qos(depth))
        self.create_subscription(KeyframeMsg, "unpose/keyframe_candidates",
                                 lambda m: self.worker.submit(("candidate", m)), reliable_qos(10))
        self.create_subscription(KeyframeMsg, "unpose/relocalization_requests",
                                 lambda m: self.worker.submit(("lost", m)), reliable_qos(10))

    def _handle(self, events: list[tuple[str, Any]]) -> None:
        # Models first: a candidate in the same batch is verified against the newest model.
        for kind, msg in sorted(events, key=lambda e: e[0] != "model"):
            try:
                if kind == "first":
                    pending = self._pending.setdefault(int(msg.object_id), PendingGraph())
                    pending.real, pending.stamp_ns = messages.keyframe_from_msg(msg), cv.stamp_to_ns(msg.header.stamp)
                    self._start(int(msg.object_id))
                elif kind == "views":
                    self._pending.setdefault(int(msg.object_id), PendingGraph()).virtual = tuple(
                        messages.keyframe_from_msg(v) for v in msg.views)
                    self._start(int(msg.object_id))
                elif kind == "model":
                    self._set_model(msg)
                elif kind == "candidate":
                    self._offer(msg)
                else:
                    self._relocalize(msg)
            except (UnposeError, ValueError) as err:
                self.stats.inc("keyframes.bad")
                self.get_logger().warning(f"{kind} of object {msg.object_id} rejected: {err}")

    def _start(self, object_id: int) -> None:
        pending = self._pending[object_id]
        if pending.real is None or pending.virtual is None:
            return
        del self._pending[object_id]
        if object_id in self.stages:
            self.stats.inc("keyframes.duplicate")
            return
        stage = BackendStage(self.config, object_id)
        record = stage.start(InitialKeyframes(True, "", pending.real, pending.virtual, None,
                                              pending.real.T_object_camera), pending.stamp_ns)
        self.stages[object_id] = stage
        self.poses_pub.publish(object_id, messages.poses_record_to_msg(record))
        self.stats.inc("objects.started")

    def _set_model(self, msg: GaussianFieldMsg) -> None:
        object_id, version = int(msg.object_id), int(msg.version)
        stage = self.stages.get(object_id)
        if stage is None or version <= self._model_versions.get(object_id, -1):
            return
        model, _ = tracking_model(messages.model_from_msg(msg), self.config)
        stage.set_model(model)
        self._model_versions[object_id] = version

    def _offer(self, msg: KeyframeMsg) -> None:
        candidate = messages.candidate_from_msg(msg)
        stage = self.stages.get(candidate.object_id)
        if stage is None:
            self.stats.inc("candidates.unknown_object")
            return
        t0 = time.perf_counter()
        verdict, record = stage.offer(candidate)
        self.stats.inc(f"candidates.{verdict.reason}")
        if record is None:
            return
        self.stats.timing("optimize", time.perf_counter() - t0)
        self.poses_pub.publish(candidate.object_id, messages.poses_record_to_msg(record))

    def _relocalize(self, msg: KeyframeMsg) -> None:
        request = messages.request_from_msg(msg)
        stage = self.stages.get(request.object_id)
        self.stats.inc("relocalization.requests")
        answer = None if stage is None else stage.relocalize(request)
        if answer is None:
            self.stats.inc("relocalization.no_answer")
            return
        state = messages.object_state(answer.object_id, stamp_ns=answer.stamp_ns, camera_frame=msg.header.frame_id,
                                      state=ObjectState.TRACKING_RELOCALIZING, T_camera_object=answer.T_camera_object,
                                      covariance=None, confidence=0.0, model_version=0, num_keyframes=0, bbox=None)
        self.publish(self.reloc_pub, ObjectArray(header=cv.header(answer.stamp_ns, msg.header.frame_id),
                                                 objects=[state]))
        self.stats.inc("relocalization.answered")

    def snapshot(self) -> dict[str, Any]:
        """Stats plus each object's graph size and verdicts."""
        snap = super().snapshot()
        snap["objects"] = {str(i): {"keyframes": len(s.poses), "graph_version": s.graph_version,
                                    "verdicts": dict(s.verdicts)} for i, s in list(self.stages.items())}
        return snap


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m unpose_ros.nodes.backend_node [--ros-args ...]``."""
    from unpose_ros.nodes.runner import run  # noqa: PLC0415

    return run(["backend"], argv)


if __name__ == "__main__":
    sys.exit(main())
