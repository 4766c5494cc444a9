"""A pose near an independent guess: the guess's rotation as a prior, the translation from the cloud.

An odometry or forward-kinematics guess of a view is often better in rotation than anything a fit
against a young model gives (LM-O references 20-30 deg apart, a model of one or two views: the fit
slid 5-170 deg away from a guess that was 1-5 deg off), while its position is worse (a camera that
drifted by a few degrees moves an object one metre away by centimetres). So:

1. translation: the model's camera-facing points, at the guess's rotation, put on the observed
   cloud's centroid (as global registration places each hypothesis), or the guess's own translation
   (``from_cloud=False``). With ``TrackerConfig.guided_from_both`` the tracker fits from both and
   keeps the better score: where the camera sees a side the young model only guessed, or part of the
   object is hidden, the two centroids differ by centimetres (LM-O ape references placed 25-27 mm off
   from guesses 10-15 mm off); it is off by default (see there);
2. Gauss-Newton point-to-plane ICP with a Gaussian prior on the rotation, centred on the guess
   (``rotation_sigma_deg``; 0 keeps the rotation fixed and fits the translation only).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial.transform import Rotation

from unpose_core.tracking.registration import visible_centroid

if TYPE_CHECKING:
    from unpose_core.interfaces import FloatArray
    from unpose_core.tracking.icp import ModelIcp


@dataclass(frozen=True)
class GuidedFitConfig:
    """The prior and the ICP stages of :func:`fit_near_guess`."""

    rotation_sigma_deg: float = 3.0
    """Rotation uncertainty of the guess (a SLAM system's drift between views, a calibrated arm's
    hand-eye error); 0 = rotation fixed to the guess."""
    point_sigma_m: float = 0.003
    """Point-to-plane residual of a right pose (sensor noise and model error)."""
    effective_points: int = 200
    """Observed points count as at most this many independent measurements (their errors are correlated:
    a young model's wrong side shifts them together), so the data cannot outvote the prior by sheer number."""
    distances: tuple[float, ...] = (0.12, 0.05, 0.02)
    """Correspondence distance of each stage, fractions of the model's diameter (at least ``min_distance_m``)."""
    min_distance_m: float = 0.004
    iterations: int = 8
    """Gauss-Newton steps per stage."""
    max_points: int = 1500


def _initial_translation(icp: ModelIcp, points: FloatArray, R: FloatArray) -> FloatArray:
    """Translation that puts the model's visible centroid at rotation ``R`` on the observed centroid."""
    c = points.mean(axis=0)
    centre = visible_centroid(icp.model, R[None], c / np.linalg.norm(c))[0]
    return np.asarray(c - centre, np.float64)


def fit_near_guess(icp: ModelIcp, points_camera: FloatArray, guess: FloatArray,
                   cfg: GuidedFitConfig | None = None, *, from_cloud: bool = True) -> FloatArray:
    """``T_camera_object`` fitted to the observed points (camera frame) with the guess's rotation as prior.

    ``from_cloud=False`` starts from the guess's own translation instead of step 1's.
    """
    cfg = cfg or GuidedFitConfig()
    Q = np.asarray(points_camera, np.float64)
    if cfg.max_points and len(Q) > cfg.max_points:
        Q = Q[:: int(np.ceil(len(Q) / cfg.max_points))]
    R_guess = np.asarray(guess, np.float64)[:3, :3]
    T = np.eye(4)
    T[:3, :3] = R_guess
    if len(Q) < 6:
        T[:3, 3] = np.asarray(guess, np.float64)[:3, 3]
        return T
    T[:3, 3] = _initial_translation(icp, Q, R_guess) if from_cloud else np.asarray(guess, np.float64)[:3, 3]
    free_rotation = cfg.rotation_sigma_deg > 0
    prior_info = 1.0 / np.deg2rad(cfg.rotation_sigma_deg) ** 2 if free_rotation else 0.0
    model_pts, model_nrm = icp.model.points, icp.model.normals
    for frac in cfg.distances:
        gate = max(frac * icp.diameter, cfg.min_distance_m)
        for _ in range(cfg.iterations):
            T_oc = np.linalg.inv(T)
            d, j = icp.table.query(Q @ T_oc[:3, :3].T + T_oc[:3, 3], gate)
            ok = j >= 0
            if ok.sum() < 6:
                break
            R, t = T[:3, :3], T[:3, 3]
            p = model_pts[j[ok]] @ R.T + t
            n = model_nrm[j[ok]] @ R.T
            r = ((Q[ok] - p) * n).sum(axis=1)
            w = (1.0 - (d[ok] / gate) ** 2) ** 2 * icp.weights[j[ok]]  # Tukey on the distance, times trust
            scale = min(float(w.sum()), cfg.effective_points) / max(float(w.sum()), 1e-12) / cfg.point_sigma_m ** 2
            J = -np.concatenate([n, np.cross(p, n)], axis=1)
            H = scale * (J * w[:, None]).T @ J
            g = scale * J.T @ (w * r)
            if free_rotation:
                e = Rotation.from_matrix(R @ R_guess.T).as_rotvec()  # the rotation away from the guess
                H[3:, 3:] += prior_info * np.eye(3)
                g[3:] += prior_info * e
                delta = -np.linalg.solve(H + 1e-12 * np.eye(6), g)
            else:
                delta = np.zeros(6)
                delta[:3] = -np.linalg.solve(H[:3, :3] + 1e-12 * np.eye(3), g[:3])
            step = np.eye(4)
            step[:3, :3] = Rotation.from_rotvec(delta[3:]).as_matrix()
            step[:3, 3] = delta[:3]
            T = step @ T
            if np.linalg.norm(delta[:3]) < 1e-6 and np.linalg.norm(delta[3:]) < 1e-6:
                break
    return T
