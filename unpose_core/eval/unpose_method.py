"""The UnPose pipeline as a benchmark method, and its ablations.

reconstruct: the first reference initialises the session (prior -> alignment -> field -> mapping);
each later reference is fused as a keyframe at its known pose, or, in setting "estimated", at the
pose the tracker finds for it (from the odometry's guess when there is one: refined by ICP, or, where
that is not healthy, fitted with the guess's rotation as a prior and its position from the cloud; then
held near the guess's rotation as far as the odometry's expected drift allows); in
setting "estimated" the GT frame is then tied to where the final model places the first reference.
estimate: per-frame, a global registration and refinement from the model alone; tracking, the session's
tracker, frame after frame from nothing but the model (it re-registers whenever tracking fails, which
on LM-O's sparsely sampled test images is most frames). The model is not changed by test frames.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from unpose_core.config_overrides import apply_overrides
from unpose_core.eval.frame_tie import retie, tie_applies
from unpose_core.eval.methods import PoseResult, Reconstruction
from unpose_core.geometry.pointcloud import invert
from unpose_core.pipeline import SessionConfig

if TYPE_CHECKING:
    from collections.abc import Sequence

    from unpose_core.eval.protocol import EstimationMode, Observation, ReferenceView
    from unpose_core.tracking import TrackResult

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class UnposeMethodConfig:
    """Session settings and the benchmark's mapping schedule."""

    session: SessionConfig = SessionConfig(auto_keyframes=False)  # noqa: RUF009
    final_iterations_per_keyframe: int = 4
    """Mapping steps per keyframe after the last reference."""
    hold_to_odometry_rotation: bool = True
    """Setting "estimated": a reference is held near the odometry's rotation, a prior as wide as the
    odometry's expected drift (``ReferenceView.odometry_rotation_sigma_deg``; :meth:`Tracker.track`)."""
    tie_to_final_model: bool = True
    """Setting "estimated": tie the GT frame to the first reference as the final model places it (``frame_tie``)."""
    # The odometry veto of estimated references is the backend's verification (one rule for the graph and
    # the benchmark): session.verification.max_guess_deviation_m / _deg.

    def guess_rotation_sigma_deg(self, ref: ReferenceView) -> float | None:
        """A reference's stated odometry rotation error where the hold is on, else None (both wirings ask here)."""
        return ref.odometry_rotation_sigma_deg if self.hold_to_odometry_rotation else None


class UnposeMethod:
    """``unpose bench --method unpose`` (and the ablations registered beside it)."""

    def __init__(self, name: str, seed: int = 0, cfg: UnposeMethodConfig | None = None) -> None:
        """A fresh session per (object, N, setting) run."""
        self.name = name
        cfg = cfg or UnposeMethodConfig()
        self.cfg = replace(cfg, session=replace(cfg.session, seed=seed))
        self.session = self.cfg.session.setup()

    def reconstruct(self, references: Sequence[ReferenceView]) -> Reconstruction:
        """Initialise from the first reference, offer the others as keyframes, as the node graph does.

        The prior stage chooses the object frame (as on the robot); the first reference's ground-truth
        pose ties it to the GT model frame (``T_gt_ours``; in setting "estimated" made again at the end,
        where the final model places that view: :func:`~unpose_core.eval.frame_tie.retie`), and every pose and point
        goes out in the GT frame. Known poses are mapped into our frame; unknown ones are tracked from the
        odometry guess. Each reference is a keyframe candidate: the backend stage verifies it
        (including the odometry veto), optimises the pose graph, and the mapping stage fuses it.
        """
        first = references[0]
        if first.T_object_camera is None:
            msg = "the first reference must carry its pose: it fixes the object frame"
            raise ValueError(msg)
        obs = first.observation
        report = self.session.initialize(obs.frame, obs.mask)
        if not report.ok:
            msg = f"initialisation failed: {report.reason}"
            raise RuntimeError(msg)
        log.info("initialised in %.1f s (prior %.1f, alignment %.1f, mapping %.1f), %d prior views%s",
                 report.seconds, report.seconds_prior, report.seconds_alignment, report.seconds_mapping,
                 report.num_virtual, f" ({report.reason})" if report.reason else "")
        T_ours_c0 = np.linalg.inv(report.T_camera_object)
        self.T_gt_ours = first.T_object_camera @ np.linalg.inv(T_ours_c0)
        for ref in references[1:]:
            o = ref.observation
            if ref.T_object_camera is not None:
                T_ours_c = np.linalg.inv(self.T_gt_ours) @ ref.T_object_camera
                # A known pose is its own independent guess, as the graph's exact TF pose is (TrackingStage.at_pose).
                verdict = self.session.add_keyframe(o.frame, o.mask, invert(T_ours_c), guess=invert(T_ours_c))
            else:
                if ref.odometry_T_ref0_camera is not None and self.session.tracking.T_world_object is None:
                    # the odometry's world is the first camera
                    self.session.tracking.anchor_world(np.eye(4))
                outcome = self.session.track_outcome(o.frame, o.mask, T_world_camera=ref.odometry_T_ref0_camera,
                                                     guess_rotation_sigma_deg=self.cfg.guess_rotation_sigma_deg(ref),
                                                     force_keyframe=True)
                verdict = outcome.verdict  # type: ignore[assignment]  # None: not located
            log.info("reference %d: %s", o.im_id, "fused" if verdict is not None and verdict.accepted
                     else f"left out ({'not located' if verdict is None else verdict.reason})")
        if len(references) > 1:
            self.session.optimize(self.cfg.final_iterations_per_keyframe * max(len(self.session.real_keyframes), 1))
            if self.cfg.tie_to_final_model and tie_applies(references):
                self.T_gt_ours = retie(self.session.model, first, self.T_gt_ours, self.cfg.session)
        poses = {obs.im_id: first.T_object_camera}
        stamps = self.session.keyframe_stamps
        for kf_id, T_ours_c in self.session.backend.record().real.items():
            if kf_id in stamps:
                poses[stamps[kf_id]] = self.T_gt_ours @ T_ours_c
        pts, cols = self.session.field.point_cloud(self.cfg.session.model_min_opacity)
        return Reconstruction(pts @ self.T_gt_ours[:3, :3].T + self.T_gt_ours[:3, 3], cols, poses)

    def _in_gt_frame(self, result: TrackResult) -> PoseResult:
        """A pose in our object frame as the GT model frame's (see :meth:`reconstruct`)."""
        T = result.T_camera_object
        return PoseResult(None if T is None else T @ np.linalg.inv(self.T_gt_ours), result.score)

    def estimate(self, observation: Observation, *, mode: EstimationMode, restart: bool = False) -> PoseResult:
        """Pose in one test frame: per-frame from the model alone, or tracked from the last test estimate.

        Per-frame: :meth:`ObjectSession.register` (global registration, then refinement; tracker state
        cleared before and after). Tracking: the session's tracker (re-registering and relocalizing
        when tracking fails); ``restart`` first clears the pose reconstruct() left in the tracker, so
        tracking starts from the model alone, never from a reference's pose.
        """
        if mode == "per-frame":
            result = self.session.register(observation.frame, observation.mask)
            return self._in_gt_frame(result)
        if restart and self.session.tracker is not None:  # None: track() below says initialize() is missing
            self.session.tracker.reset()
        result = self.session.track(observation.frame, observation.mask, add_keyframes=False)
        return self._in_gt_frame(result)


def configs() -> dict[str, UnposeMethodConfig]:
    """Name -> configuration of the method and its ablations (what ``--set`` overrides)."""
    base = UnposeMethodConfig()
    return {
        "unpose": base,
        "unpose-no-uncertainty": replace(base, session=replace(base.session, use_uncertainty=False)),
        "unpose-no-prior": replace(base, session=replace(base.session, prior="none")),
        "unpose-no-ba": replace(base, session=replace(base.session, use_backend=False)),
    }


def factories() -> dict[str, object]:
    """Name -> factory(seed, overrides) of the method and its ablations.

    Overrides name fields of :class:`UnposeMethodConfig`, e.g. ``session.prior=wonder3d``.
    """

    def factory(name: str, cfg: UnposeMethodConfig) -> object:
        return lambda seed, options=(): UnposeMethod(name, seed, apply_overrides(cfg, options))

    return {name: factory(name, cfg) for name, cfg in configs().items()}
