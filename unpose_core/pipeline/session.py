"""The in-process wiring of the four stages for one object: direct calls, deterministic.

Usage::

    session = SessionConfig().setup()
    report = session.initialize(frame, mask)          # prior stage -> mapping stage (+ backend, tracking)
    result = session.track(next_frame, next_mask)     # tracking stage; proposals go through the backend

The node graph runs the same stages, one per node, with the same records on its topics
(``unpose_ros/nodes``); ``unpose bench`` measures this wiring and ``unpose bench --through-graph`` the
graph. The order of calls here is the order the records flow there:
tracking -> (candidate) -> backend verifies and optimises -> (poses) -> mapping -> (model) -> tracking.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from unpose_core.errors import UnposeError
from unpose_core.geometry.pointcloud import invert
from unpose_core.pipeline.backend_stage import BackendStage
from unpose_core.pipeline.mapping_stage import MappingStage
from unpose_core.pipeline.prior_stage import PipelineError, PriorStage
from unpose_core.pipeline.records import (
    CANDIDATE_ID_BIT,
    InitialKeyframes,
    KeyframeCandidate,
    TrackOutcome,
    Verdict,
    candidate_keyframe_id,
)
from unpose_core.pipeline.tracking_stage import TrackingStage, tracking_model
from unpose_core.tracking.observation import clean_depth

if TYPE_CHECKING:
    import numpy.typing as npt

    from unpose_core.gaussians.field import GaussianField
    from unpose_core.gaussians.keyframe import Keyframe
    from unpose_core.interfaces import FloatArray, RgbdFrame
    from unpose_core.pipeline.config import SessionConfig
    from unpose_core.prior.interface import MultiViewPrior
    from unpose_core.tracking import ObjectModel, Tracker, TrackResult

log = logging.getLogger(__name__)
SessionError = PipelineError
"""The session's errors are the stages' (kept under this name for callers)."""


@dataclass(frozen=True)
class InitReport:
    """Outcome of :meth:`ObjectSession.initialize`."""

    ok: bool
    reason: str
    T_camera_object: FloatArray
    num_virtual: int
    num_gaussians: int
    seconds_prior: float
    seconds_alignment: float
    seconds_mapping: float
    seconds_first_mapping: float = 0.0
    """Of ``seconds_mapping``, until the rough first model reached tracking (``first_model_iterations``)."""

    @property
    def seconds(self) -> float:
        """Total initialisation time."""
        return self.seconds_prior + self.seconds_alignment + self.seconds_mapping

    @property
    def seconds_to_first_model(self) -> float:
        """Prior, alignment and the first mapping pass: when the graph can publish a first pose."""
        return self.seconds_prior + self.seconds_alignment + (self.seconds_first_mapping or self.seconds_mapping)


class ObjectSession:
    """One object's stages, called in the order the node graph's records flow."""

    def __init__(self, cfg: SessionConfig, prior: MultiViewPrior | None = None, *, object_id: int = 1,
                 build_prior: bool = True) -> None:
        """Empty session; call :meth:`initialize` with the first view."""
        self.cfg = cfg
        self.object_id = object_id
        self.prior_stage = PriorStage(cfg, prior, build_prior=build_prior)
        self.mapping: MappingStage | None = None
        self.tracking = TrackingStage(cfg, object_id)
        self.backend = BackendStage(cfg, object_id)
        self.relocalizations = 0
        self.verdicts: list[tuple[int, Verdict]] = []
        """(stamp, verdict) of every keyframe candidate offered."""
        self.keyframe_stamps: dict[int, int] = {}
        """Keyframe id -> stamp of the frame it came from (the fused candidates)."""

    # --- state -------------------------------------------------------------------------------------
    @property
    def prior(self) -> MultiViewPrior | None:
        """The prior backend."""
        return self.prior_stage.prior

    @property
    def initialized(self) -> bool:
        """True once a model exists."""
        return self.mapping is not None and self.mapping.field.num > 0

    @property
    def field(self) -> GaussianField:
        """The object's Gaussian field."""
        return self._mapping().field

    @property
    def version(self) -> int:
        """Model version (bumped by every mapping update)."""
        return 0 if self.mapping is None else self.mapping.version

    @property
    def model(self) -> ObjectModel:
        """The tracking model of the current field (points with trust weights)."""
        if self.tracking.model is None:
            msg = "session not initialised"
            raise SessionError(msg)
        return self.tracking.model

    @property
    def tracker(self) -> Tracker | None:
        """The tracking stage's tracker."""
        return self.tracking.tracker

    @property
    def real_keyframes(self) -> dict[int, FloatArray]:
        """Keyframe id -> T_object_camera of the real keyframes in the model."""
        return {} if self.mapping is None else self.mapping.real_keyframes

    def _mapping(self) -> MappingStage:
        if self.mapping is None:
            msg = "session not initialised"
            raise SessionError(msg)
        return self.mapping

    # --- pipeline ----------------------------------------------------------------------------------
    def initialize(self, frame: RgbdFrame, mask: npt.NDArray[np.generic],
                   T_object_camera: FloatArray | None = None) -> InitReport:
        """Build the model from the first view (and the prior); the object's pose there is known."""
        init = self.prior_stage.initialize(frame, mask, T_object_camera=T_object_camera)
        if not init.ok or init.real is None:
            return InitReport(False, init.reason, np.eye(4), 0, 0, init.seconds_prior, init.seconds_alignment, 0.0)
        return self.initialize_from_keyframes(init, frame.stamp_ns)

    def initialize_from_keyframes(self, init: InitialKeyframes, stamp_ns: int = 0) -> InitReport:
        """Map the prior stage's keyframes, start the backend and the tracker (as the graph's nodes do)."""
        if init.real is None:
            msg = "no real keyframe to start from"
            raise SessionError(msg)
        t0 = time.perf_counter()
        self.mapping = MappingStage(self.cfg, self.object_id)
        poses = self.backend.start(init, stamp_ns)
        self.mapping.start(init, stamp_ns)
        try:
            self._publish_model()
        except PipelineError as err:
            return InitReport(False, f"the first view left an unusable model: {err}", init.T_camera_object,
                              len(init.virtual), self.field.num, init.seconds_prior, init.seconds_alignment,
                              time.perf_counter() - t0)
        self.tracking.set_keyframe_poses(poses)
        self.tracking.reset(init.T_camera_object)
        first = time.perf_counter() - t0
        # The rough first model, then the settled one, as the graph's mapper publishes them.
        if self.mapping.settle():
            self._publish_model()
        return InitReport(True, init.reason, init.T_camera_object, len(init.virtual), self.field.num,
                          init.seconds_prior, init.seconds_alignment, time.perf_counter() - t0, first)

    def _publish_model(self) -> None:
        """Mapping's new model goes to tracking and to the backend's verification (one build for both)."""
        record = self._mapping().record()
        try:
            built = tracking_model(record, self.cfg)
        except UnposeError as err:
            raise SessionError(str(err)) from None
        self.tracking.set_model(record, built)
        self.backend.set_model(built[0])

    def _unique_id(self, stamp_ns: int) -> int:
        kf_id = candidate_keyframe_id(stamp_ns)
        known = self._mapping().known | set(self.backend.poses)
        while kf_id in known:  # frames without stamps (tests, datasets): ids stay unique
            kf_id = CANDIDATE_ID_BIT | ((kf_id + 1) % CANDIDATE_ID_BIT)
        return kf_id

    def offer(self, candidate: KeyframeCandidate) -> Verdict:
        """Backend (verify, pose graph) then mapping, as the graph does with a keyframe candidate."""
        candidate = replace(candidate, keyframe_id=self._unique_id(candidate.stamp_ns))
        verdict, poses = self.backend.offer(candidate)
        self.verdicts.append((candidate.stamp_ns, verdict))
        if not verdict.accepted or poses is None:
            return verdict
        self.keyframe_stamps[candidate.keyframe_id] = candidate.stamp_ns
        self._mapping().integrate(poses, {candidate.keyframe_id: candidate.keyframe})
        self._publish_model()
        self.tracking.set_keyframe_poses(poses)
        return verdict

    def add_keyframe(self, frame: RgbdFrame, mask: npt.NDArray[np.generic], T_camera_object: FloatArray, *,
                     guess: FloatArray | None = None, registered: bool = False) -> Verdict:
        """Offer a real view at a known (or tracked) pose as a keyframe; the verdict says if it was fused."""
        self._mapping()
        kf = self._keyframe(frame, self.tracking.clean(frame, mask), T_camera_object)
        candidate = KeyframeCandidate(self.object_id, 0, frame.stamp_ns, kf, registered=registered,
                                      T_object_camera_guess=None if guess is None else invert(guess),
                                      reason="requested")
        return self.offer(candidate)

    @staticmethod
    def _keyframe(frame: RgbdFrame, mask: npt.NDArray[np.generic], T_camera_object: FloatArray) -> Keyframe:
        from unpose_core.gaussians.keyframe import Keyframe  # noqa: PLC0415

        T_oc = np.linalg.inv(np.asarray(T_camera_object, dtype=np.float64))
        return Keyframe(frame.color, clean_depth(frame.depth), np.asarray(mask).astype(bool), frame.intrinsics, T_oc)

    def optimize(self, iterations: int) -> None:
        """Extra mapping steps over all keyframes (e.g. when the robot pauses)."""
        self._mapping().refine(iterations)
        self._publish_model()

    def track(self, frame: RgbdFrame, mask: npt.NDArray[np.generic], *, add_keyframes: bool | None = None,
              guess: FloatArray | None = None, T_world_camera: FloatArray | None = None,
              guess_rotation_sigma_deg: float | None = None) -> TrackResult:
        """Pose of the object in ``frame``; the policy's proposals are verified and fused.

        ``guess``: an independent ``T_camera_object``; ``T_world_camera``: the camera's odometry / TF pose,
        from which the tracking stage makes the guess (:meth:`TrackingStage.world_guess`);
        ``guess_rotation_sigma_deg``: how far the guess's rotation may be off (:meth:`Tracker.track`).
        """
        return self.track_outcome(frame, mask, add_keyframes=add_keyframes, guess=guess, T_world_camera=T_world_camera,
                                  guess_rotation_sigma_deg=guess_rotation_sigma_deg).result

    def track_outcome(self, frame: RgbdFrame, mask: npt.NDArray[np.generic], *, add_keyframes: bool | None = None,
                      guess: FloatArray | None = None, T_world_camera: FloatArray | None = None,
                      guess_rotation_sigma_deg: float | None = None, force_keyframe: bool = False) -> TrackOutcome:
        """:meth:`track` with the whole outcome (proposal, relocalization, the backend's verdict).

        ``force_keyframe`` proposes the frame whatever the policy says (the graph's ``capture_keyframe``);
        it is still verified.
        """
        if not self.tracking.ready:
            msg = "initialize() must run before track()"
            raise SessionError(msg)
        outcome = self.tracking.track(frame, mask, guess=guess, T_world_camera=T_world_camera,
                                      guess_rotation_sigma_deg=guess_rotation_sigma_deg,
                                      propose_keyframes=add_keyframes, force_keyframe=force_keyframe)
        if outcome.request is not None:
            answer = self.backend.relocalize(outcome.request)
            if answer is not None:
                self.relocalizations += 1
                outcome = self.tracking.apply_relocalization(answer, frame, mask, outcome.result)
                if add_keyframes is False:
                    outcome = replace(outcome, candidate=None)
        if outcome.candidate is not None:
            outcome = replace(outcome, verdict=self.offer(outcome.candidate))
        return outcome

    def register(self, frame: RgbdFrame, mask: npt.NDArray[np.generic]) -> TrackResult:
        """Pose from the model alone (global registration, then refinement): no earlier pose used or kept."""
        if not self.tracking.ready:
            msg = "initialize() must run before register()"
            raise SessionError(msg)
        guesses = []
        if self.cfg.feature_hypotheses and np.asarray(mask).any():
            # The keyframes' features are part of the model: their matches give a pose hypothesis that the
            # icosphere's may miss (a view whose shape is ambiguous but whose texture is not).
            answer = self.backend.relocalize(self.tracking.request(frame, mask))
            if answer is not None:
                guesses.append(answer.T_camera_object)
        return self.tracking.register(frame, mask, guesses)

    def measured_share(self, frame: RgbdFrame, mask: npt.NDArray[np.generic], T_camera_object: FloatArray) -> float:
        """Share of the observed surface on measured model points (the keyframe policy's cue)."""
        return self.tracking.measured_share(frame, mask, T_camera_object)

    # --- persistence -------------------------------------------------------------------------------
    def save(self, directory: Path | str) -> None:
        """Write the field, the real keyframes and the pose state so a restarted process resumes."""
        from unpose_core.pipeline.persistence import save_session  # noqa: PLC0415

        save_session(self, Path(directory))

    @classmethod
    def load(cls, directory: Path | str, cfg: SessionConfig | None = None) -> ObjectSession:
        """Resume from :meth:`save`'s files (the prior views are not kept; mapping goes on from the field)."""
        from unpose_core.pipeline.persistence import load_session  # noqa: PLC0415

        return load_session(Path(directory), cfg)
