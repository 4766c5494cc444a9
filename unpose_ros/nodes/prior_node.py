"""prior_node: the first view of each object -> the prior's virtual keyframes + the first real keyframe.

In: colour, depth, camera_info, instance labels (synchronized, sensor-data QoS); ``unpose/gaussian_fields``
(objects that already have a model, e.g. reloaded from disk, are not initialized again).
Out (reliable, transient local): ``unpose/prior_views`` (PriorViews, ids 1..k) and ``unpose/keyframes``
(the real first keyframe, id 0). It hosts :class:`unpose_core.pipeline.PriorStage`.

The prior backend is ``session.prior`` (``embedded`` | ``wonder3d`` | ``none``); Wonder3D reads
``session.wonder3d.checkpoint``, ``.laplace_path``, ``.device`` and ``.steps`` (declared with the rest of
:class:`~unpose_core.pipeline.SessionConfig`) and fails at start, naming the path, when its weights are missing.
"""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import replace
from typing import TYPE_CHECKING, Any

from unpose_msgs.msg import GaussianField as GaussianFieldMsg
from unpose_msgs.msg import Keyframe as KeyframeMsg
from unpose_msgs.msg import PriorViews

from unpose_core.errors import UnposeError
from unpose_core.io.errors import ImageError
from unpose_core.io.messages import labels_from_msg
from unpose_core.pipeline import PriorStage, SessionConfig
from unpose_core.pipeline.identity import IdentityGate
from unpose_ros import conversions as cv
from unpose_ros.nodes import messages
from unpose_ros.nodes.base import UnposeNode, latched_qos
from unpose_ros.nodes.frames import FrameInput, count_frame_problems, decode_frame

if TYPE_CHECKING:
    from collections.abc import Sequence

    import numpy as np

    from unpose_core.interfaces import RgbdFrame
    from unpose_core.io.sync import SyncGroup
    from unpose_core.prior.alignment import AlignmentResult


class PriorNode(UnposeNode):
    """Initializes every new object id seen in the instance labels, once."""

    def __init__(self, **kwargs: Any) -> None:  # noqa: ANN401
        """Declare parameters, build the prior, subscribe."""
        super().__init__("unpose_prior", **kwargs)
        self.config = self.declare_config("session", SessionConfig())
        self.objects = set(self.param("objects", [0], "object ids to initialize; [0] = every id in the labels"))
        self.objects.discard(0)
        self.min_mask_px = self.param("min_mask_px", 1500, "smallest mask (pixels) worth initializing from")
        self.retry_s = self.param("retry_period_s", 1.0, "after a failed initialization, wait this long")
        self.prior_retries = self.param("prior_retries", 2, "views tried again, retry_period_s apart, when the "
                                        "prior cannot be aligned to one, before a model starts from the view alone")
        self.camera_frame = self.param("camera_frame", "", "override of the images' frame_id")
        try:
            self.stage = PriorStage(self.config)
        except UnposeError as err:
            self.get_logger().fatal(f"cannot build the {self.config.prior} prior: {err}")
            raise
        self.get_logger().info(f"prior backend: {self.config.prior}")
        depth = self.param("history_depth", 32, "transient-local history of prior views and keyframes")
        self.views_pub = self.create_publisher(PriorViews, "unpose/prior_views", latched_qos(depth))
        self.keyframe_pub = self.create_publisher(KeyframeMsg, "unpose/keyframes", latched_qos(depth))
        # Which ids get a model: seen stably, not a duplicate of a modelled object (pipeline/identity.py).
        self.gate = IdentityGate(replace(self.config.identity, min_pixels=self.min_mask_px))
        self._next_try: dict[int, float] = {}
        self._prior_rejections: dict[int, int] = {}
        self._status: dict[int, str] = {}
        self.gate_lock = threading.Lock()
        self._last_stamp_ns = 0
        self.create_subscription(GaussianFieldMsg, "unpose/gaussian_fields", self._on_field, latched_qos(depth))
        self.worker = self.make_worker("prior", self._handle, capacity=1)
        self.inputs = FrameInput(self, self.worker.submit, on_time_reset=self._on_time_reset)

    def _on_field(self, msg: GaussianFieldMsg) -> None:
        with self.gate_lock:
            self.gate.mark_modelled(int(msg.object_id))

    def _on_time_reset(self) -> None:
        with self.gate_lock:
            self.gate.reset_time()

    def _wanted(self, object_id: int) -> bool:
        return (not self.objects or object_id in self.objects) and not self.gate.is_modelled(object_id) \
            and time.monotonic() >= self._next_try.get(object_id, 0.0)

    def _gate(self, stamp_ns: int, labels: np.ndarray) -> list[int]:
        """Ids to initialise in this frame; the gate's refusals are counted."""
        with self.gate_lock:
            report = self.gate.observe(stamp_ns, labels)
        for new, twin in report.duplicates:
            self.stats.inc("objects.duplicate_refused")
            self.get_logger().warning(f"id {new} covers the same region as object {twin}: not modelled twice")
        self.stats.inc("objects.id_swaps", len(report.swaps))
        for object_id in report.evicted:
            self._status.pop(object_id, None)
            self._next_try.pop(object_id, None)
            self._prior_rejections.pop(object_id, None)
            self.stats.inc("objects.evicted")
        return [i for i in report.ready if self._wanted(i)]

    def _handle(self, groups: list[SyncGroup[Any]]) -> None:
        try:
            self._initialize_new(groups[0])
        finally:
            self._last_stamp_ns = max(self._last_stamp_ns, groups[0].stamp_ns)

    def _initialize_new(self, group: SyncGroup[Any]) -> None:
        try:
            labels = labels_from_msg(group.items["mask"])  # cheap first look: anything new in this frame?
            if not labels.any():
                self.stats.inc("frames.empty_mask")
                return
            todo = self._gate(group.stamp_ns, labels)
            if not todo:
                self.stats.inc("frames.nothing_new")
                return
            frame = decode_frame(group)
        except (ImageError, ValueError) as err:
            self.stats.inc("frames.bad")
            self.warn_throttled("bad_frame", f"bad frame at {group.stamp_ns} ns: {err}")
            return
        self.stats.inc("frames.decoded")
        count_frame_problems(self, frame)
        camera_frame = self.camera_frame or frame.frame_id
        for object_id in todo:
            self._try(object_id, frame, camera_frame)
        self._last_stamp_ns = max(self._last_stamp_ns, frame.stamp_ns)
        self.publish_stats()  # at once: replays wait on it to know a new object is being modelled

    def _try(self, object_id: int, frame: RgbdFrame, camera_frame: str) -> None:
        mask = frame.labels == object_id
        if int(mask.sum()) < self.min_mask_px:
            self.stats.inc("objects.small_mask")
            self._status[object_id] = "small_mask"
            return
        t0 = time.perf_counter()
        try:
            init = self.stage.initialize(frame, mask)
        except (UnposeError, ValueError) as err:
            init = None
            reason = f"{type(err).__name__}: {err}"
        else:
            reason = init.reason
        self.stats.timing("initialize", time.perf_counter() - t0)
        if init is None or not init.ok or init.real is None:
            self.stats.inc("objects.init_failed")
            self._next_try[object_id] = time.monotonic() + self.retry_s
            self.warn_throttled("init_failed",
                                f"object {object_id}: cannot initialize at {frame.stamp_ns} ns: {reason}")
            self._status[object_id] = "failed"
            return
        if self._retry_prior(object_id, init.alignment, frame.stamp_ns, reason):
            return
        views = [messages.keyframe_to_msg(kf, object_id=object_id, keyframe_id=k + 1, stamp_ns=frame.stamp_ns,
                                          frame_id=camera_frame) for k, kf in enumerate(init.virtual)]
        self.publish(self.keyframe_pub, messages.keyframe_to_msg(
            init.real, object_id=object_id, keyframe_id=0, stamp_ns=frame.stamp_ns, frame_id=camera_frame))
        self.publish(self.views_pub, PriorViews(header=cv.header(frame.stamp_ns, camera_frame),
                                                object_id=object_id, source_stamp=cv.time_msg(frame.stamp_ns),
                                                views=views))
        with self.gate_lock:
            self.gate.mark_modelled(object_id)
        self._status[object_id] = "initialized"
        self.stats.inc("objects.initialized")
        self.get_logger().info(f"object {object_id}: initialized at {frame.stamp_ns} ns with {len(views)} prior "
                               f"views in {time.perf_counter() - t0:.2f} s{'; ' + reason if reason else ''}")

    def _retry_prior(self, object_id: int, alignment: AlignmentResult | None, stamp_ns: int, reason: str) -> bool:
        """True when a view the prior could not be aligned to is set aside for a later one.

        A view the prior's shape does not fit (the demo's mug, half hidden behind the box until 3.6 s:
        ICP fitness 0.53-0.58 against 0.60-0.82 a second later) would start a model of that view alone,
        which loses the object as soon as the camera shows another side.
        """
        if alignment is None or alignment.ok:
            return False
        tries = self._prior_rejections.get(object_id, 0)
        if tries >= self.prior_retries:
            self.stats.inc("objects.prior_not_used")
            return False
        self._prior_rejections[object_id] = tries + 1
        self._next_try[object_id] = time.monotonic() + self.retry_s
        self._status[object_id] = "prior_rejected"
        self.stats.inc("objects.prior_retry")
        self.get_logger().info(f"object {object_id}: {reason} at {stamp_ns} ns; trying a later view "
                               f"({tries + 1} of {self.prior_retries})")
        return True

    def snapshot(self) -> dict[str, Any]:
        """Stats plus the newest stamp handled and each object's initialization status."""
        snap = super().snapshot()
        snap["last_stamp_ns"] = self._last_stamp_ns
        snap["objects"] = {str(i): s for i, s in list(self._status.items())}
        return snap


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m unpose_ros.nodes.prior_node [--ros-args ...]``."""
    from unpose_ros.nodes.runner import run  # noqa: PLC0415

    return run(["prior"], argv)


if __name__ == "__main__":
    sys.exit(main())
