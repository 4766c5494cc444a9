"""Backend stage: one object's keyframe database and pose graph; it decides which candidates are fused.

1. Start: the prior's views (fixed) and the first real view (fixed: it defines the object frame).
2. A candidate: verified against the current model (:mod:`unpose_core.pipeline.verification`) and
   the keyframe limit; an accepted one joins the database and the GTSAM pose graph (odometry and
   loop edges from SIFT matches; optionally ICP edges to its neighbours and the model, and its
   independent pose guess as a prior), the graph is optimised, and the refined poses go to mapping and
   tracking (``KeyframePosesRecord``). With ``use_backend`` off (the "no bundle adjustment"
   ablation) accepted candidates keep their tracked poses.
3. Relocalization: a lost frame is matched against the keyframes (retrieval + PnP).
Every verdict is counted by reason in :attr:`BackendStage.verdicts`.
"""

from __future__ import annotations

import logging
from collections import Counter
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

from unpose_core.backend import BackendError, View
from unpose_core.pipeline.records import (
    FIRST_KEYFRAME_ID,
    KeyframePosesRecord,
    RelocalizationAnswer,
    Verdict,
    is_real_keyframe,
)
from unpose_core.pipeline.verification import verify_candidate

if TYPE_CHECKING:
    from unpose_core.backend import Backend
    from unpose_core.gaussians.keyframe import Keyframe
    from unpose_core.interfaces import FloatArray
    from unpose_core.pipeline.config import SessionConfig
    from unpose_core.pipeline.records import InitialKeyframes, KeyframeCandidate, RelocalizationRequest
    from unpose_core.tracking import ObjectModel

log = logging.getLogger(__name__)


class BackendStage:
    """Verification, pose graph and relocalization of one object."""

    def __init__(self, cfg: SessionConfig, object_id: int) -> None:
        """Empty: :meth:`start` with the first view's keyframes."""
        self.cfg = cfg
        self.object_id = object_id
        self.backend: Backend | None = cfg.backend.setup() if cfg.use_backend else None
        self.poses: dict[int, FloatArray] = {}
        self.fixed: set[int] = set()
        self.graph_version = 0
        self.stamp_ns = 0
        """Stamp of the first view: the moment that defines the object frame (a TF lookup needs it)."""
        self.model: ObjectModel | None = None
        self._tree: cKDTree | None = None
        self.verdicts: Counter[str] = Counter()

    @property
    def started(self) -> bool:
        """True once the first view is in."""
        return FIRST_KEYFRAME_ID in self.poses

    def start(self, initial: InitialKeyframes, stamp_ns: int = 0) -> KeyframePosesRecord:
        """Step 1."""
        if initial.real is None:
            msg = "no real keyframe to start from"
            raise BackendError(msg)
        ids = list(range(1, len(initial.virtual) + 1))
        if self.backend is not None:
            self.backend.add_virtual_keyframes(initial.virtual, ids)
            self.backend.add_keyframe(initial.real, keyframe_id=FIRST_KEYFRAME_ID)
        self.poses = {FIRST_KEYFRAME_ID: np.asarray(initial.real.T_object_camera, np.float64)}
        self.poses |= {k: np.asarray(v.T_object_camera, np.float64) for k, v in zip(ids, initial.virtual, strict=True)}
        self.fixed = set(self.poses)
        self.stamp_ns = stamp_ns
        return self.record()

    def restore(self, real: dict[int, Keyframe]) -> None:
        """Start from saved real keyframes (the prior views are not kept); the first stays fixed."""
        for kf_id, kf in sorted(real.items()):
            if self.backend is not None:
                try:
                    self.backend.add_keyframe(kf, keyframe_id=kf_id)
                except BackendError as err:
                    log.warning("object %d: keyframe %d not in the restored pose graph: %s", self.object_id, kf_id,
                                err)
            self.poses[kf_id] = np.asarray(kf.T_object_camera, np.float64)
        self.fixed = {FIRST_KEYFRAME_ID} & set(self.poses)

    def set_model(self, model: ObjectModel) -> None:
        """The model candidates are verified against (the latest the mapping stage made)."""
        self.model, self._tree = model, cKDTree(model.points)

    def verify(self, candidate: KeyframeCandidate) -> Verdict:
        """Step 2's checks, without changing anything."""
        if candidate.keyframe_id in self.poses:
            return Verdict(False, "duplicate")
        if not self.started:
            return Verdict(False, "not_started")
        if sum(1 for k in self.poses if is_real_keyframe(k)) >= self.cfg.max_keyframes:
            return Verdict(False, "keyframe_limit")
        if self.model is None or self._tree is None:
            return Verdict(False, "no_model")
        return verify_candidate(candidate, self.model, self._tree, self.cfg.verification)

    def offer(self, candidate: KeyframeCandidate) -> tuple[Verdict, KeyframePosesRecord | None]:
        """Step 2: (verdict, the refined poses when accepted)."""
        verdict = self.verify(candidate)
        self.verdicts[verdict.reason] += 1
        if not verdict.accepted:
            log.info("object %d: keyframe candidate %d rejected (%s)", self.object_id, candidate.keyframe_id,
                     verdict.reason)
            return verdict, None
        self.poses[candidate.keyframe_id] = np.asarray(candidate.keyframe.T_object_camera, np.float64)
        if self.backend is not None:
            self._optimize(candidate)
        self.graph_version += 1
        return verdict, self.record()

    def _optimize(self, candidate: KeyframeCandidate) -> None:
        if self.backend is None:  # the "no bundle adjustment" ablation: poses stay as tracked
            return
        keyframe_id, c = candidate.keyframe_id, self.cfg.backend
        try:
            self.backend.add_keyframe(candidate.keyframe, keyframe_id=keyframe_id)
            if c.icp.enabled and c.icp.to_model and self.model is not None:
                self.backend.add_model_edge(keyframe_id, self.model.points, self.model.normals, self.model.weights)
            if c.guess_prior.enabled and candidate.T_object_camera_guess is not None:
                self.backend.add_pose_guess(keyframe_id, candidate.T_object_camera_guess)
            result = self.backend.optimize()
        except BackendError as err:
            log.warning("object %d: pose graph not updated: %s", self.object_id, err)
            return
        if not np.isfinite(result.final_error):
            return
        for k, T in result.poses.items():
            if k in self.poses and k not in self.fixed and k not in result.fixed:
                self.poses[k] = np.asarray(T, np.float64)
        log.debug("object %d: pose graph error %.3g -> %.3g in %.2f s", self.object_id, result.initial_error,
                  result.final_error, result.seconds)

    def record(self) -> KeyframePosesRecord:
        """The current keyframe poses (what ``unpose/keyframe_poses`` carries)."""
        return KeyframePosesRecord(self.object_id, self.graph_version, dict(self.poses), frozenset(self.fixed),
                                   self.stamp_ns)

    def relocalize(self, request: RelocalizationRequest) -> RelocalizationAnswer | None:
        """Step 3: a pose hint for the request's frame, or None."""
        if self.backend is None:
            return None
        try:
            loc = self.backend.relocalize(View.from_keyframe(request.keyframe))
        except BackendError:
            return None
        if loc is None:
            return None
        return RelocalizationAnswer(self.object_id, request.stamp_ns, loc.T_camera_object)
