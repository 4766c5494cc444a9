"""Tracking stage: one object's pose in every frame, keyframe proposals and relocalization requests.

1. The model: the field's opaque Gaussians thinned to surface points, each weighted by the trust of
   its nearest Gaussian (:func:`tracking_model`), so ICP leans on measured surface.
2. A frame: with an independent guess (odometry, forward kinematics through TF) the tracker starts
   from it; else from its own prediction; failed health checks re-register.
3. Per-frame estimation (:meth:`TrackingStage.register`): global registration from the model alone,
   no earlier pose used or kept (the BOP / paper protocol).
4. Keyframe proposals by the one policy (:mod:`unpose_core.pipeline.keyframe_policy`); a lost object
   yields a relocalization request, and the backend's answer is verified on the frame it was
   computed for (:meth:`TrackingStage.apply_relocalization`).
"""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

from unpose_core.gaussians.field import GaussianArrays, GaussianField
from unpose_core.gaussians.keyframe import Keyframe
from unpose_core.geometry.pointcloud import invert, pixels_to_points
from unpose_core.pipeline import keyframe_policy
from unpose_core.pipeline.masked_depth import robust_mask
from unpose_core.pipeline.provisional import PROVISIONAL_VERSION, ProvisionalModel, carried_pose, view_model
from unpose_core.pipeline.records import (
    FIRST_KEYFRAME_ID,
    KeyframeCandidate,
    KeyframePosesRecord,
    RelocalizationRequest,
    TrackOutcome,
    candidate_keyframe_id,
    is_real_keyframe,
)
from unpose_core.tracking import ObjectModel, TrackingState, TrackResult
from unpose_core.tracking.errors import TrackingError
from unpose_core.tracking.observation import clean_depth
from unpose_core.tracking.symmetry import Symmetry, closest_equivalent, detect_symmetry

if TYPE_CHECKING:
    from collections.abc import Mapping, Sequence

    import numpy.typing as npt

    from unpose_core.interfaces import FloatArray, RgbdFrame
    from unpose_core.pipeline.config import SessionConfig
    from unpose_core.pipeline.records import ModelRecord, RelocalizationAnswer
    from unpose_core.tracking import Tracker

MIN_MODEL_POINTS = 10


def tracking_model(record: ModelRecord, cfg: SessionConfig) -> tuple[ObjectModel, GaussianField]:
    """Step 1: surface points of a model record with trust weights, and the field for rendering.

    Raises:
        TrackingError: When fewer than :data:`MIN_MODEL_POINTS` finite opaque Gaussians remain.

    """
    arrays = record.arrays
    finite = np.all(np.isfinite(arrays.means), axis=1) & np.isfinite(arrays.radii) & np.isfinite(arrays.opacities)
    if not finite.all():  # a corrupted model file or message: its NaN Gaussians must not reach ICP
        arrays = GaussianArrays(arrays.means[finite], arrays.radii[finite], arrays.colors[finite],
                                arrays.opacities[finite])
    gaussian_field = GaussianField.from_arrays(arrays)
    model = ObjectModel.from_field(gaussian_field, version=record.version, min_opacity=cfg.model_min_opacity,
                                   max_points=cfg.model_max_points)
    if len(model.points) < MIN_MODEL_POINTS:
        msg = f"object {record.object_id}: model v{record.version} has only {len(model.points)} surface points"
        raise TrackingError(msg)
    if record.trust is not None and len(record.trust) == len(finite):
        trust = np.asarray(record.trust, np.float64)[finite]
        activated = gaussian_field.to_arrays()  # the values point_cloud() thresholds, as from_field saw them
        opaque = activated.opacities >= cfg.model_min_opacity
        means = activated.means[opaque].astype(np.float64)
        if len(means):
            _, j = cKDTree(means).query(model.points)
            model = replace(model, weights=trust[opaque][j])
    return model, gaussian_field


def prepared_tracking_model(record: ModelRecord, cfg: SessionConfig) -> tuple[ObjectModel, GaussianField]:
    """:func:`tracking_model` with the closest-point tables its tracker looks up already built.

    The tables are most of a model swap's cost; a node builds them before it takes the lock that frames wait on.
    """
    model, gaussian_field = tracking_model(record, cfg)
    model_symmetry(model, cfg)
    tracker = cfg.tracker
    for cells in {tracker.icp.table_cells_per_diameter, tracker.registration.quick_icp.table_cells_per_diameter,
                  tracker.registration.icp.table_cells_per_diameter}:
        model.closest_points(cells)
    return model, gaussian_field


PROVISIONAL_HISTORY = 900
"""Poses kept while tracking a provisional model (30 s at 30 Hz: the prior's first view is among them)."""


def model_symmetry(model: ObjectModel, cfg: SessionConfig) -> Symmetry:
    """The model's symmetries (detected once per model, kept with it); none when detection is off."""
    sym_cfg = cfg.symmetry
    if sym_cfg is None:
        return Symmetry()
    return model.derived(("symmetry", sym_cfg), lambda: detect_symmetry(model, sym_cfg))


class TrackingStage:
    """Tracks one object against the latest model version."""

    def __init__(self, cfg: SessionConfig, object_id: int) -> None:
        """No model yet: :meth:`set_model` first."""
        self.cfg = cfg
        self.object_id = object_id
        self.tracker: Tracker | None = None
        self.model: ObjectModel | None = None
        self.version = -1
        self._tree: cKDTree | None = None
        self.real_keyframes: dict[int, FloatArray] = {}
        """Graph id -> T_object_camera of the model's real keyframes (the policy's reference views)."""
        self._last_candidate_ns: int | None = None
        self.T_world_object: FloatArray | None = None
        """Where the (static) object is in a world frame whose camera poses are known (TF, odometry)."""
        self.last_rejected_share = 0.0
        """Share of the last frame's valid masked pixels the robust mask removed."""
        self.symmetry = Symmetry()
        """The current model's symmetries (what ObjectState publishes)."""
        self._share_cache: tuple[int, FloatArray, float] | None = None
        """(model version, viewing direction, share) of the last measured share."""
        self.provisional: ProvisionalModel | None = None
        """Set while tracking the first view's surface (:mod:`unpose_core.pipeline.provisional`)."""
        self._provisional_poses: dict[int, FloatArray] = {}
        """Stamp -> tracked pose against the provisional model (carries the pose over to the real one)."""
        self._last_output: FloatArray | None = None
        self.branch_keeps = 0
        """Tracked poses moved back onto the last output's branch (a symmetric jump that was not published)."""

    @property
    def ready(self) -> bool:
        """True once a model is set."""
        return self.tracker is not None

    @property
    def state(self) -> TrackingState:
        """The tracker's state (UNINITIALIZED before a model)."""
        return TrackingState.UNINITIALIZED if self.tracker is None else self.tracker.state

    def set_model(self, record: ModelRecord, model: tuple[ObjectModel, GaussianField] | None = None, *,
                  first_view: tuple[int, FloatArray] | None = None) -> bool:
        """Use a newer model version (``model`` = :func:`tracking_model` of it, when already built); pose kept.

        After a provisional model, ``first_view`` (stamp, ``T_object_camera`` of the real model's first view)
        carries the tracked pose into the real model's frame; without it the object is registered again.
        Returns False for a version not newer than the current one. Raises TrackingError for an unusable model.
        """
        if record.version <= self.version and self.tracker is not None:
            return False
        obj_model, gaussian_field = model if model is not None else tracking_model(record, self.cfg)
        if self.tracker is None:
            self.tracker = self.cfg.tracker.setup(obj_model, gaussian_field)
        else:
            self.tracker.set_model(obj_model, gaussian_field)
        if self.provisional is not None:
            tracked = self.tracker.T_camera_object if self.tracker.state == TrackingState.OK else None
            carried = (None if tracked is None or first_view is None
                       else carried_pose(tracked, self.provisional, self._provisional_poses, first_view))
            views = self.tracker.views  # remembered in the provisional model's frame: moved into the real one
            if carried is None or tracked is None:
                views.clear()
            else:
                views.reframe(invert(tracked) @ carried)
            self.reset(carried)
            self.provisional, self._provisional_poses = None, {}
        self.model, self.version, self._tree = obj_model, record.version, cKDTree(obj_model.points)
        self.symmetry = model_symmetry(obj_model, self.cfg)
        return True

    def start_provisional(self, frame: RgbdFrame, mask: npt.NDArray[np.generic]) -> bool:
        """Track from this view's own surface until the first model arrives; False if too little is seen."""
        if self.tracker is not None:
            return False
        provisional = view_model(frame, self.clean(frame, mask))
        if provisional is None:
            return False
        self.tracker = self.cfg.tracker.setup(provisional.model, None)
        self.tracker.reset(invert(provisional.T_object_camera))
        self.model, self.version = provisional.model, PROVISIONAL_VERSION
        self._tree = cKDTree(provisional.model.points)
        self.provisional = provisional
        self._provisional_poses = {frame.stamp_ns: invert(provisional.T_object_camera)}
        return True

    def set_keyframe_poses(self, poses: KeyframePosesRecord | Mapping[int, FloatArray]) -> None:
        """The real keyframes' current poses (from the backend), which the keyframe policy compares with."""
        items = poses.poses if isinstance(poses, KeyframePosesRecord) else poses
        self.real_keyframes = {k: np.asarray(T) for k, T in items.items() if is_real_keyframe(k)}

    def anchor_world(self, T_world_camera_first: FloatArray) -> None:
        """Fix the object in the world: the camera's world pose at the first view times the first keyframe's pose."""
        first = self.real_keyframes.get(FIRST_KEYFRAME_ID)
        if first is None:
            msg = f"object {self.object_id}: no first keyframe pose to anchor"
            raise TrackingError(msg)
        self.T_world_object = np.asarray(T_world_camera_first, np.float64) @ invert(first)

    def world_guess(self, T_world_camera: FloatArray) -> FloatArray | None:
        """``T_camera_object`` of the static object seen from a camera at ``T_world_camera`` (None before anchoring).

        This is how a known camera motion (an arm's forward kinematics through TF, a SLAM system's odometry)
        becomes the tracker's starting point, or the pose itself when it is exact. The object is placed
        from the first view's anchor, not from a later keyframe: guessing through the keyframe nearest in
        time chained one misplaced reference into every later one (synthetic bleach bottle, N = 16: all
        15 references 5 cm off).
        """
        if self.T_world_object is None:
            return None
        return invert(T_world_camera) @ self.T_world_object

    def reset(self, T_camera_object: FloatArray | None = None) -> None:
        """Forget the motion (and the pose, unless one is given)."""
        self._last_output = None
        if self.tracker is not None:
            self.tracker.reset(T_camera_object)

    def _keep_branch(self, result: TrackResult, *, guessed: bool = False) -> TrackResult:
        """A tracked pose on the last output's branch among its symmetric equivalents (same view, no jump).

        ``guessed``: an independent guess (odometry, TF) placed the pose; it, not the last output, says
        which branch (a keyframe far from the last output may be turned more than half a symmetry).
        """
        T = result.T_camera_object
        if result.state != TrackingState.OK or T is None:
            return result
        if not guessed and self._last_output is not None and (self.symmetry.discrete or self.symmetry.continuous_axes):
            kept = closest_equivalent(T, self._last_output, self.symmetry)
            if not np.allclose(kept, T):
                self.branch_keeps += 1
                if self.tracker is not None:
                    self.tracker.T_camera_object = kept  # go on tracking from the published branch
                result = replace(result, T_camera_object=kept)
        self._last_output = result.T_camera_object
        return result

    def clean(self, frame: RgbdFrame, mask: npt.NDArray[np.generic]) -> npt.NDArray[np.bool_]:
        """The mask's robust object surface (:mod:`unpose_core.pipeline.masked_depth`); share rejected kept."""
        cleaned = robust_mask(np.asarray(frame.depth), mask, frame.intrinsics.fx, self.cfg.observation)
        self.last_rejected_share = cleaned.rejected_share
        return cleaned.mask

    def _require(self) -> Tracker:
        if self.tracker is None:
            msg = f"object {self.object_id}: no model to track against"
            raise TrackingError(msg)
        return self.tracker

    # --- frames ------------------------------------------------------------------------------------
    def track(self, frame: RgbdFrame, mask: npt.NDArray[np.generic], *, guess: FloatArray | None = None,
              T_world_camera: FloatArray | None = None, guess_rotation_sigma_deg: float | None = None,
              propose_keyframes: bool | None = None, force_keyframe: bool = False,
              defer_registration: bool = False) -> TrackOutcome:
        """Step 2 and 4 for one frame; ``guess`` is an independent ``T_camera_object`` (odometry / TF).

        ``T_world_camera`` (the camera's odometry / TF pose) gives the guess (:meth:`world_guess`) when none
        is given; ``guess_rotation_sigma_deg``, how far its rotation may be off, holds the pose near it
        (:meth:`Tracker.track`). ``defer_registration``: a frame that needs a global registration returns at
        once in state RELOCALIZING; :meth:`relocate` runs it (a node does, beside the frame stream).
        """
        tracker = self._require()
        if guess is None and T_world_camera is not None:
            guess = self.world_guess(np.asarray(T_world_camera, np.float64))
        mask = self.clean(frame, mask)
        provisional = self.provisional is not None
        try:
            result = tracker.track(frame, mask, guess=guess, guess_rotation_sigma_deg=guess_rotation_sigma_deg,
                                   register=not (defer_registration or provisional))
        except (TrackingError, ValueError, np.linalg.LinAlgError) as err:
            result = TrackResult(tracker.T_camera_object, TrackingState.LOST, 0.0, 0.0, float("inf"),
                                 reason=f"{type(err).__name__}: {err}")
        if provisional:  # the first view's surface: tracked, nothing learnt from it
            if result.state == TrackingState.RELOCALIZING and defer_registration:
                # Registered against that surface in the background (relocate): inline it would hold up every
                # frame, and without it an object lost before its first model (the bag's loop jump) stayed
                # lost until that model came, 150-180 frames later.
                return TrackOutcome(result)
            return TrackOutcome(self._provisional_result(frame.stamp_ns, result))
        if result.state == TrackingState.RELOCALIZING:
            return TrackOutcome(result)
        result = self._keep_branch(result, guessed=guess is not None)
        return self._outcome(frame, mask, result, guess, propose_keyframes, force_keyframe)

    def _provisional_result(self, stamp_ns: int, result: TrackResult) -> TrackResult:
        if result.state == TrackingState.OK and result.T_camera_object is not None:
            self._provisional_poses[stamp_ns] = result.T_camera_object
            while len(self._provisional_poses) > PROVISIONAL_HISTORY:
                self._provisional_poses.pop(next(iter(self._provisional_poses)))
            return result
        self._require().state = TrackingState.LOST
        return replace(result, state=TrackingState.LOST, reason=f"provisional model: {result.reason}")

    def relocate(self, frame: RgbdFrame, mask: npt.NDArray[np.generic]) -> TrackOutcome:
        """Step 3 for a frame :meth:`track` deferred: global registration, the last pose among the hypotheses.

        Tracking goes on from the answer (OK), or the next frame is deferred again (LOST, with a request to
        the backend, as :meth:`track` makes one).
        """
        tracker = self._require()
        mask = self.clean(frame, mask)
        last = tracker.T_camera_object
        try:
            result = tracker.register(frame, mask, guesses=() if last is None else (last,), recall=True)
        except (TrackingError, ValueError, np.linalg.LinAlgError) as err:
            tracker.state = TrackingState.LOST
            result = TrackResult(last, TrackingState.LOST, 0.0, 0.0, float("inf"),
                                 reason=f"{type(err).__name__}: {err}")
        if self.provisional is not None:  # no keyframes and no backend request from a provisional model
            return TrackOutcome(self._provisional_result(frame.stamp_ns, result))
        result = self._keep_branch(result)
        return self._outcome(frame, mask, result, None, propose=False, force=False)

    def at_pose(self, frame: RgbdFrame, mask: npt.NDArray[np.generic], T_camera_object: FloatArray, *,
                force_keyframe: bool = False) -> TrackOutcome:
        """A frame whose pose is known (a calibrated arm's forward kinematics, a benchmark's known poses)."""
        tracker = self._require()
        mask = self.clean(frame, mask)
        T = np.asarray(T_camera_object, np.float64)
        tracker.reset(T)
        result = TrackResult(T, TrackingState.OK, 1.0, 1.0, 0.0)
        return self._outcome(frame, mask, result, T, None, force_keyframe)

    def register(self, frame: RgbdFrame, mask: npt.NDArray[np.generic],
                 guesses: Sequence[FloatArray] = ()) -> TrackResult:
        """Step 3: the pose from the model alone; the tracker's state is cleared before and after.

        ``guesses`` (poses from the model's keyframes, e.g. feature matches) compete with the hypotheses.
        """
        tracker = self._require()
        mask = self.clean(frame, mask)
        tracker.reset()
        try:
            result = tracker.register(frame, mask, guesses)
        except (TrackingError, ValueError, np.linalg.LinAlgError) as err:
            result = TrackResult(None, TrackingState.LOST, 0.0, 0.0, float("inf"), reason=str(err))
        tracker.reset()
        return result

    def apply_relocalization(self, answer: RelocalizationAnswer, frame: RgbdFrame, mask: npt.NDArray[np.generic],
                             failed: TrackResult) -> TrackOutcome:
        """Track the request's frame again from the backend's hint; keep the failure unless that is healthy."""
        tracker = self._require()
        mask = self.clean(frame, mask)
        tracker.reset(answer.T_camera_object)
        retried = tracker.track(frame, mask)
        if retried.state != TrackingState.OK:
            tracker.reset(None)
            tracker.state = TrackingState.LOST
            return TrackOutcome(failed, notes=("relocalization_rejected",))
        outcome = self._outcome(frame, mask, self._keep_branch(retried), None, None, force=False)
        return replace(outcome, notes=("relocalized",))

    def _outcome(self, frame: RgbdFrame, mask: npt.NDArray[np.generic], result: TrackResult,
                 guess: FloatArray | None, propose: bool | None, force: bool) -> TrackOutcome:
        if result.state != TrackingState.OK or result.T_camera_object is None:
            if result.state == TrackingState.LOST and self.cfg.use_backend and np.asarray(mask).any():
                return TrackOutcome(result, request=self._request(frame, mask, result.T_camera_object))
            return TrackOutcome(result)
        propose = self.cfg.auto_keyframes if propose is None else propose
        # At max_keyframes the backend refuses every candidate: proposing more would only load three nodes.
        if not force and (not propose or len(self.real_keyframes) >= self.cfg.max_keyframes):
            return TrackOutcome(result)
        interval_ns = round(self.cfg.keyframe_min_interval_s * 1e9)
        too_soon = (self._last_candidate_ns is not None and 0 <= frame.stamp_ns - self._last_candidate_ns < interval_ns)
        if too_soon and not force:
            return TrackOutcome(result)
        share = self._cached_share(frame, mask, result.T_camera_object)
        decision = keyframe_policy.decide(self.cfg, result.score, result.T_camera_object,
                                          self.real_keyframes.values(), share)
        if not force and not decision.propose:
            return TrackOutcome(result, measured_share=share)
        self._last_candidate_ns = frame.stamp_ns
        T_oc = invert(result.T_camera_object)
        kf = Keyframe(frame.color, clean_depth(frame.depth), np.asarray(mask).astype(bool), frame.intrinsics, T_oc)
        candidate = KeyframeCandidate(self.object_id, candidate_keyframe_id(frame.stamp_ns), frame.stamp_ns, kf,
                                      registered=result.registered,
                                      T_object_camera_guess=None if guess is None else invert(guess),
                                      reason="requested" if force else decision.reason)
        return TrackOutcome(result, candidate=candidate, measured_share=share)

    def request(self, frame: RgbdFrame, mask: npt.NDArray[np.generic]) -> RelocalizationRequest:
        """A relocalization request for ``frame`` (its cleaned mask), as a lost track makes one."""
        return self._request(frame, self.clean(frame, mask), None)

    def _request(self, frame: RgbdFrame, mask: npt.NDArray[np.generic],
                 T_camera_object: FloatArray | None) -> RelocalizationRequest:
        T = T_camera_object if T_camera_object is not None else np.eye(4)
        kf = Keyframe(frame.color, clean_depth(frame.depth), np.asarray(mask).astype(bool), frame.intrinsics,
                      invert(T))
        return RelocalizationRequest(self.object_id, frame.stamp_ns, kf)

    def _cached_share(self, frame: RgbdFrame, mask: npt.NDArray[np.generic], T_camera_object: FloatArray) -> float:
        """:meth:`measured_share`, reused while the model and the seen side (viewing direction) stay the same."""
        direction = keyframe_policy.viewing_direction(invert(T_camera_object))
        cached = self._share_cache
        reuse_cos = np.cos(np.radians(self.cfg.measured_share_reuse_deg))
        if (cached is not None and self.cfg.measured_share_reuse_deg > 0 and cached[0] == self.version
                and float(direction @ cached[1]) >= reuse_cos):
            return cached[2]
        share = self.measured_share(frame, mask, T_camera_object)
        self._share_cache = (self.version, direction, share)
        return share

    def measured_share(self, frame: RgbdFrame, mask: npt.NDArray[np.generic], T_camera_object: FloatArray) -> float:
        """Share of the frame's observed surface on measured model points (the policy's cue (b))."""
        if self.model is None or self._tree is None:
            return 1.0
        v, u = np.nonzero(np.asarray(mask).astype(bool))
        step = max(1, len(v) // 1000)  # the share of 1000 evenly spread pixels is as good as of all
        v, u = v[::step], u[::step]
        z = np.asarray(frame.depth)[v, u]
        ok = np.isfinite(z) & (z > 0)
        pts = pixels_to_points(u[ok], v[ok], z[ok], frame.intrinsics)
        return keyframe_policy.measured_share(pts, T_camera_object, self.model, self._tree,
                                              self.cfg.measured_tolerance_m)
