"""Per-object tracker: predict, refine, check health, re-register on failure.

Health signals (the paper's relocalization triggers): (a) the share of observed object pixels the
model explains at the estimate (render-and-compare inliers; the backend's frame-to-keyframe matches
can replace it), (b) the geometric discrepancy between the observed cloud and the posed model. A
frame failing either goes to global registration, seeded with the prediction and the last good pose.
"""

from __future__ import annotations

import logging
import time
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial.transform import Rotation

from unpose_core.geometry.pointcloud import rotation_angle_deg
from unpose_core.tracking.errors import TrackingError
from unpose_core.tracking.guided import GuidedFitConfig, fit_near_guess
from unpose_core.tracking.icp import ModelIcp
from unpose_core.tracking.observation import ObjectObservation, observe
from unpose_core.tracking.refine import IcpRefiner, PoseRefiner, RenderRefiner
from unpose_core.tracking.registration import Registrar
from unpose_core.tracking.scoring import score_poses
from unpose_core.tracking.types import ObjectModel, TrackingState, TrackResult
from unpose_core.tracking.view_memory import ViewMemory

if TYPE_CHECKING:
    from collections.abc import Sequence

    import numpy.typing as npt

    from unpose_core.gaussians.field import GaussianField
    from unpose_core.interfaces import FloatArray, RgbdFrame
    from unpose_core.tracking.tracker_config import TrackerConfig

log = logging.getLogger(__name__)


def _scaled_motion(V: FloatArray, s: float) -> FloatArray:
    """``V^s`` for a rigid motion, by scaling its rotation angle and translation."""
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(Rotation.from_matrix(V[:3, :3]).as_rotvec() * s).as_matrix()
    out[:3, 3] = V[:3, 3] * s
    return out


class Tracker:
    """Tracks one object; feed it frames in time order."""

    def __init__(self, cfg: TrackerConfig, model: ObjectModel, gaussian_field: GaussianField | None = None) -> None:
        """Start uninitialised (the first frame registers)."""
        self.cfg = cfg
        self.state = TrackingState.UNINITIALIZED
        self.T_camera_object: FloatArray | None = None
        self._T_prev: FloatArray | None = None
        self.frames = 0
        self.registrations = 0
        self._last_points: FloatArray | None = None
        self._last_healthy: tuple[FloatArray, int] | None = None
        """The last accepted pose and its frame number (for :attr:`TrackerConfig.retrack_frames`)."""
        self.views = ViewMemory(cfg.recall_views, cfg.recall_distinct_deg, cfg.recall_distinct_m)
        self.recalls = 0
        """Losses ended by a remembered view instead of a registration."""
        self.set_model(model, gaussian_field)

    def set_model(self, model: ObjectModel, gaussian_field: GaussianField | None = None) -> None:
        """Use a new model version (after mapping); the pose state is kept."""
        if len(model.points) < 10:
            msg = f"model has only {len(model.points)} points"
            raise TrackingError(msg)
        self.model = model
        self.registrar = Registrar(model, self.cfg.registration)
        self.icp = ModelIcp(model, self.cfg.icp)
        self.refiners: list[PoseRefiner] = [IcpRefiner(self.icp)]
        if self.cfg.render_refine is not None and gaussian_field is not None:
            self.refiners.append(RenderRefiner(gaussian_field, self.cfg.render_refine))

    def reset(self, T_camera_object: FloatArray | None = None) -> None:
        """Forget the motion; with a pose (e.g. from relocalization) continue tracking from it.

        Without a pose tracking starts from nothing: the remembered views go too.
        """
        self._T_prev = None
        self._last_healthy = None
        if T_camera_object is None:
            self.views.clear()
        self.T_camera_object = None if T_camera_object is None else np.asarray(T_camera_object, np.float64)
        self.state = TrackingState.UNINITIALIZED if T_camera_object is None else TrackingState.OK

    def predict(self) -> FloatArray | None:
        """Damped constant-velocity prediction of the next pose (camera frame)."""
        if self.T_camera_object is None:
            return None
        if self._T_prev is None:
            return self.T_camera_object
        V = self.T_camera_object @ np.linalg.inv(self._T_prev)
        return _scaled_motion(V, self.cfg.velocity_damping) @ self.T_camera_object

    def health(self, obs: ObjectObservation, T: FloatArray) -> tuple[float, float, float]:
        """(score, inlier ratio, discrepancy in metres) of ``T`` in ``obs``."""
        s = score_poses(self.model, T[None], obs, fine=True, cfg=self.cfg.registration.scoring)
        return float(s.score[0]), float(s.inlier_ratio[0]), self.icp.discrepancy(obs.points, T)

    def _healthy(self, inliers: float, discrepancy: float) -> bool:
        return (inliers >= self.cfg.min_inlier_ratio
                and discrepancy <= self.cfg.max_discrepancy_fraction * max(self.model.diameter, 1e-3))

    def track(self, frame: RgbdFrame, mask: npt.NDArray[np.generic], *, guess: FloatArray | None = None,
              guess_rotation_sigma_deg: float | None = None, register: bool = True) -> TrackResult:
        """Estimate the object's pose in ``frame`` given its instance ``mask``.

        ``guess``: an independent ``T_camera_object`` (odometry, forward kinematics) to start from, refined
        by ICP as a prediction is. When that is not healthy, the guess is fitted with its rotation as a
        prior (:mod:`unpose_core.tracking.guided`) before falling back to global registration (the guess
        among its candidates): a young model's registration lands far from a view's true pose.

        ``guess_rotation_sigma_deg``: how far the guess's rotation may be off (odometry's drift since the
        first view, an arm's hand-eye error). Given, a pose tracked from the guess is fitted once more with
        the guess's rotation as a prior of that weight (:meth:`_held_near_guess`); None = ICP's rotation as it is.

        ``register=False``: where global registration would come next, return at once in state RELOCALIZING
        (the last pose kept) and leave it to :meth:`register` (a node runs it beside the frame stream).
        """
        t0 = time.perf_counter()
        result, obs = self._track(frame, mask, guess, register, t0)
        # A global registration is not held: it is an answer of its own, which a pose far from the guess
        # (dragged back near it here) would hide from the backend's odometry veto.
        if (guess is None or guess_rotation_sigma_deg is None or obs is None or result.state != TrackingState.OK
                or result.registered or guess_rotation_sigma_deg > self.cfg.max_held_guess_sigma_deg):
            return result
        return self._held_near_guess(result, obs, np.asarray(guess, np.float64), guess_rotation_sigma_deg, t0)

    def _held_near_guess(self, result: TrackResult, obs: ObjectObservation, guess: FloatArray, sigma_deg: float,
                         t0: float) -> TrackResult:
        """``result`` refitted from its position and the guess's rotation, that rotation a prior of ``sigma_deg``.

        ICP against a young model turns a view by degrees where the guess is better (LM-O eggbox: first
        references placed 4-8 deg off from guesses 1.3-1.9 deg off), and every model fused from such views
        is turned as a whole (test frames 4-7 deg off). Kept only where still healthy.
        """
        assert result.T_camera_object is not None  # noqa: S101 - an OK result has a pose
        start = np.array(result.T_camera_object, np.float64)
        start[:3, :3] = guess[:3, :3]
        cfg = replace(self.cfg.guided or GuidedFitConfig(),
                      rotation_sigma_deg=max(sigma_deg * self.cfg.guess_rotation_sigma_scale,
                                             self.cfg.min_guess_rotation_sigma_deg))
        T = fit_near_guess(self.icp, obs.points, start, cfg, from_cloud=False)
        score, inliers, disc = self.health(obs, T)
        if not self._healthy(inliers, disc):
            log.debug("fit held near the guess not healthy (inliers %.2f): ICP's pose kept", inliers)
            return result
        self.T_camera_object = T
        self._last_healthy = (T, self.frames)
        cov = self.icp.covariance(obs.points[:: max(1, len(obs.points) // 1000)], T)
        return replace(result, T_camera_object=T, score=score, inlier_ratio=inliers, discrepancy_m=disc,
                       covariance=cov, seconds=time.perf_counter() - t0)

    def _track(self, frame: RgbdFrame, mask: npt.NDArray[np.generic], guess: FloatArray | None, register: bool,
               t0: float) -> tuple[TrackResult, ObjectObservation | None]:
        """:meth:`track` without the hold near the guess; the frame's observation too (None: not visible)."""
        if guess is not None:
            self.reset(guess)
        self.frames += 1
        try:
            obs = observe(frame, mask, min_pixels=self.cfg.min_pixels, max_points=self.cfg.max_observed_points,
                          seed=self.cfg.seed + self.frames)
        except TrackingError as err:
            # Not visible enough: keep the last pose, say so; the motion model restarts.
            if self.state == TrackingState.OK:
                self.state = TrackingState.LOST
            self._T_prev = None
            return TrackResult(self.T_camera_object, self.state, 0.0, 0.0, float("inf"),
                               seconds=time.perf_counter() - t0, reason=str(err)), None
        self._last_points = obs.points
        pred = self.predict()  # the guess, when one is given
        if pred is not None and self.state == TrackingState.OK:
            T = pred
            for refiner in self.refiners:
                T = refiner.refine(frame, np.asarray(mask, bool), obs, T)
            score, inliers, disc = self.health(obs, T)
            # A guess vouches for its rotation: ICP that slid far from it found another (symmetric) fit.
            kept = guess is None or rotation_angle_deg(T[:3, :3], np.asarray(guess)[:3, :3]) <= self.cfg.guess_cone_deg
            if kept and self._healthy(inliers, disc):
                return self._accept(T, score, inliers, disc, registered=False, t0=t0), obs
            log.debug("track check failed (inliers %.2f, discrepancy %.1f mm)", inliers, disc * 1e3)
            second = self._second_chance(obs, pred, t0) if guess is None and self.cfg.second_chance_icp else None
            if second is not None:
                return second, obs
        recovered = self._retrack(frame, mask, obs, t0) if guess is None else self._guided(obs, guess, t0)
        if recovered is not None:
            return recovered, obs
        if not register:
            self.state = TrackingState.RELOCALIZING
            self._T_prev = None
            return TrackResult(self.T_camera_object, TrackingState.RELOCALIZING, 0.0, 0.0, float("inf"),
                               seconds=time.perf_counter() - t0, reason="registration deferred"), obs
        # With an independent guess (odometry, TF) the guess, not an old view, says where to look, and a
        # registration far from it is vetoed before fusion; a recalled pose would pass as tracked.
        return self._register(obs, [g for g in (pred, self.T_camera_object) if g is not None], t0,
                              recall=guess is None), obs

    def _recall(self, obs: ObjectObservation, t0: float) -> TrackResult | None:
        """Registration's ICP from every remembered view at once; the best at registration's bar, else None."""
        starts = self.views.candidates(obs.points.mean(axis=0))
        if not len(starts):
            return None
        fit = self.registrar.icp.refine_many(obs.points, starts).T_camera_object
        ranked = score_poses(self.model, fit, obs, fine=True, cfg=self.cfg.registration.scoring)
        # A fit counts when it lands near any remembered view, not only the one it started from: after a
        # camera jump back to the first view, ICP from the last view turned 70 deg onto the first view's
        # pose, and that fit, ranked best, was refused while the first view's own fit ranked lower.
        turn, nearest = self.views.nearest(fit)
        order = [i for i in np.argsort(-ranked.ranking) if turn[i] <= self.cfg.recall_cone_deg]
        for i in order[:2]:  # the runner-up too: the best may fail the bar
            start = self.views.views[nearest[i]].T_camera_object
            result = self._accept_at_registration_bar(obs, fit[i], start, t0, self.cfg.recall_cone_deg)
            if result is not None:
                self._T_prev = None  # no velocity across the gap
                self.recalls += 1
                return result
        return None

    def _second_chance(self, obs: ObjectObservation, pred: FloatArray, t0: float) -> TrackResult | None:
        """After a failed check: registration's longer ICP from the prediction, at registration's bar.

        The frame ICP (two short stages) lands short on a turning mug, whose next registration then
        finds a healthy pose from this very prediction (inliers 0.54-0.78 against 0.2-0.45): this does
        that step alone, for a few ms instead of a 0.2-0.5 s registration.
        """
        T = self.registrar.icp.refine_many(obs.points, np.asarray(pred, np.float64)[None]).T_camera_object[0]
        return self._accept_at_registration_bar(obs, T, pred, t0)

    def _accept_at_registration_bar(self, obs: ObjectObservation, T: FloatArray, T_start: FloatArray,
                                    t0: float, cone_deg: float | None = None) -> TrackResult | None:
        """``T`` accepted at registration's score bar and healthy, within ``cone_deg`` of ``T_start``; else None.

        ``cone_deg`` defaults to ``guess_cone_deg``. ICP that turned far from where it started found another
        fit: an object back 40 deg away converged 90 deg off yet passed the health check.
        """
        cone = self.cfg.guess_cone_deg if cone_deg is None else cone_deg
        score, inliers, disc = self.health(obs, T)
        if (score < self.cfg.min_registration_score or not self._healthy(inliers, disc)
                or rotation_angle_deg(T[:3, :3], T_start[:3, :3]) > cone):
            return None
        return self._accept(T, score, inliers, disc, registered=False, t0=t0)

    def _retrack(self, frame: RgbdFrame, mask: npt.NDArray[np.generic], obs: ObjectObservation,
                 t0: float) -> TrackResult | None:
        """Shortly after a loss: ICP from the last healthy pose; the result if healthy, else None."""
        if self.state == TrackingState.OK or self._last_healthy is None:
            return None  # tracking from the prediction just ran (or nothing was ever tracked)
        T, frame_no = self._last_healthy
        if self.frames - frame_no > self.cfg.retrack_frames:
            return None
        T_last = T
        for refiner in self.refiners:
            T = refiner.refine(frame, np.asarray(mask, bool), obs, T)
        result = self._accept_at_registration_bar(obs, T, T_last, t0)  # it stands in for a registration
        if result is not None:
            self._T_prev = None  # no velocity across the gap
        return result

    def _guided(self, obs: ObjectObservation, guess: FloatArray, t0: float) -> TrackResult | None:
        """The guess fitted with its rotation as a prior; the result if healthy, else None."""
        if self.cfg.guided is None:
            return None
        fit = self._guided_fit(obs, np.asarray(guess, np.float64), self.cfg.guided)
        if fit is None:
            log.debug("guided fit not healthy: re-registering")
            return None
        T, score, inliers, disc = fit
        self._T_prev = None  # the guess, not the motion model, placed it
        return self._accept(T, score, inliers, disc, registered=False, t0=t0)

    def _guided_fit(self, obs: ObjectObservation, guess: FloatArray,
                    cfg: GuidedFitConfig) -> tuple[FloatArray, float, float, float] | None:
        """(pose, score, inliers, discrepancy) of the fit near ``guess`` when healthy enough, else None."""
        best = None
        for from_cloud in (True, False) if self.cfg.guided_from_both else (True,):
            T = fit_near_guess(self.icp, obs.points, guess, cfg, from_cloud=from_cloud)
            score, inliers, disc = self.health(obs, T)
            if (inliers >= self.cfg.min_guided_inlier_ratio and self._healthy(1.0, disc)
                    and (best is None or score > best[1])):
                best = (T, score, inliers, disc)
        return best

    def fit_position(self, frame: RgbdFrame, mask: npt.NDArray[np.generic], T_camera_object: FloatArray) -> TrackResult:
        """The model moved onto ``frame``'s cloud with ``T_camera_object``'s rotation held (no state kept).

        One partial view fixes where the model is far better than how it is turned (a flat or smooth side
        lets ICP slide by degrees), so only the position is fitted.
        """
        t0 = time.perf_counter()
        obs = observe(frame, mask, min_pixels=self.cfg.min_pixels, max_points=self.cfg.max_observed_points,
                      seed=self.cfg.seed)
        T = fit_near_guess(self.icp, obs.points, np.asarray(T_camera_object, np.float64),
                           replace(self.cfg.guided or GuidedFitConfig(), rotation_sigma_deg=0.0), from_cloud=False)
        score, inliers, disc = self.health(obs, T)
        state = TrackingState.OK if self._healthy(inliers, disc) else TrackingState.LOST
        return TrackResult(T, state, score, inliers, disc, seconds=time.perf_counter() - t0,
                           reason="" if state == TrackingState.OK else "position fit not healthy")

    def register(self, frame: RgbdFrame, mask: npt.NDArray[np.generic],
                 guesses: Sequence[FloatArray] = (), *, recall: bool = False) -> TrackResult:
        """Global registration regardless of the state (first frame, or a forced relocalization).

        ``guesses`` join the hypotheses (a deferred registration passes the last tracked pose).
        ``recall``: try the remembered views first (a deferred registration while tracking; never in
        per-frame estimation, which must use the model alone).
        """
        t0 = time.perf_counter()
        obs = observe(frame, mask, min_pixels=self.cfg.min_pixels, max_points=self.cfg.max_observed_points,
                      seed=self.cfg.seed)
        self._last_points = obs.points
        return self._register(obs, [np.asarray(g, np.float64) for g in guesses], t0, recall=recall)

    def _register(self, obs: ObjectObservation, guesses: list[FloatArray], t0: float, *, recall: bool) -> TrackResult:
        recalled = self._recall(obs, t0) if recall else None
        if recalled is not None:
            return recalled
        self.registrations += 1
        self.state = TrackingState.RELOCALIZING if self.state != TrackingState.UNINITIALIZED else self.state
        reg = self.registrar.register(obs, guesses)
        disc = self.icp.discrepancy(obs.points, reg.T_camera_object)
        if reg.score >= self.cfg.min_registration_score and self._healthy(reg.inlier_ratio, disc):
            self._T_prev = None  # a jump: no velocity across it
            return self._accept(reg.T_camera_object, reg.score, reg.inlier_ratio, disc, registered=True, t0=t0)
        self.state = TrackingState.LOST
        self._T_prev = None
        # The best guess still goes out (a benchmark scores it; a grasp planner must check the state).
        self.T_camera_object = reg.T_camera_object
        return TrackResult(reg.T_camera_object, TrackingState.LOST, reg.score, reg.inlier_ratio, disc, registered=True,
                           seconds=time.perf_counter() - t0,
                           reason=f"registration score {reg.score:.2f}, inliers {reg.inlier_ratio:.2f}, "
                                  f"discrepancy {disc * 1e3:.1f} mm")

    def _accept(self, T: FloatArray, score: float, inliers: float, disc: float, *, registered: bool,
                t0: float) -> TrackResult:
        if not registered:
            self._T_prev = self.T_camera_object
        self.T_camera_object = T
        self.state = TrackingState.OK
        self._last_healthy = (T, self.frames)
        pts = self._last_points
        if pts is not None and len(pts):
            self.views.remember(T, pts.mean(axis=0))
        cov = None if pts is None else self.icp.covariance(pts[:: max(1, len(pts) // 1000)], T)
        return TrackResult(T, TrackingState.OK, score, inliers, disc, registered=registered,
                           seconds=time.perf_counter() - t0, covariance=cov)
