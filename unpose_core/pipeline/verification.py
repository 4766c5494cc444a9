"""The one check a keyframe candidate passes before it is fused (the backend stage calls it).

A wrongly placed keyframe corrupts the model for every later frame, so a candidate must agree with
what the model already knows:
1. enough masked depth (``too_few_points``);
2. geometry: most of its observed points lie on the posed model (``geometry``);
3. colour: the model surface that real keyframes measured, where the candidate sees it, has the
   candidate's colours (``colour``); a confidently flipped pose of a geometrically symmetric object
   passes 2 but fails here, because its texture lands on the wrong side. The check abstains where an
   independent guess (odometry, TF, a known pose) vouches for the rotation, the candidate turned less
   than ``max_guess_deviation_deg`` from it: a flip is then excluded, and a surface whose colour
   changes with the view (LM-O's eggbox: 27-49 % of its measured points agreed at the ground-truth
   pose) must not keep a right view out;
4. consistency with an independent guess: a pose that only re-registration found, far from the
   odometry / TF guess, is another solution, not this view (``guess_deviation``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from unpose_core.geometry.pointcloud import backproject, pixels_in_view, rotation_angle_deg
from unpose_core.pipeline.records import KeyframeCandidate, Verdict

if TYPE_CHECKING:
    from scipy.spatial import cKDTree

    from unpose_core.interfaces import FloatArray
    from unpose_core.pipeline.config import VerificationConfig
    from unpose_core.tracking import ObjectModel


def deviates_from_guess(T_object_camera: FloatArray, guess: FloatArray, max_m: float, max_deg: float) -> bool:
    """True when two camera poses differ by more than ``max_m`` or ``max_deg``."""
    dt = float(np.linalg.norm(T_object_camera[:3, 3] - guess[:3, 3]))
    return dt > max_m or rotation_angle_deg(T_object_camera[:3, :3], guess[:3, :3]) > max_deg


def colour_agreement(candidate: KeyframeCandidate, model: ObjectModel, tolerance: float,
                     depth_tolerance_m: float = 0.01, window_px: int = 3) -> tuple[float, int]:
    """(share of agreeing colours, count) over measured model points the candidate sees unoccluded."""
    if model.weights is None:
        return float("nan"), 0
    kf = candidate.keyframe
    measured = model.weights >= 1.0
    pts, cols = model.points[measured], model.colors[measured].astype(np.float64) / 255.0
    u, v, z, ok = pixels_in_view(pts, kf.T_object_camera, kf.intrinsics)
    seen = np.zeros(len(z), bool)
    seen[ok] = kf.mask[v[ok], u[ok]] & (kf.depth[v[ok], u[ok]] > 0)
    seen[seen] &= np.abs(kf.depth[v[seen], u[seen]] - z[seen]) < depth_tolerance_m
    if not seen.any():
        return float("nan"), 0
    # A point agrees when some pixel within ``window_px`` has its colour: a few millimetres of pose error
    # shift fine texture by pixels, a wrong solution moves it across the object.
    h, w = kf.mask.shape
    best = np.full(int(seen.sum()), np.inf)
    for dv in range(-window_px, window_px + 1):
        for du in range(-window_px, window_px + 1):
            vv, uu = np.clip(v[seen] + dv, 0, h - 1), np.clip(u[seen] + du, 0, w - 1)
            pixel = kf.color[vv, uu].astype(np.float64) / 255.0
            best = np.minimum(best, np.max(np.abs(pixel - cols[seen]), axis=1))
    return float(np.mean(best < tolerance)), int(seen.sum())


def verify_candidate(candidate: KeyframeCandidate, model: ObjectModel, tree: cKDTree,
                     cfg: VerificationConfig) -> Verdict:
    """Checks 1-4 of the module docstring, in that order; the first failure is the reason."""
    kf = candidate.keyframe
    pts, _ = backproject(kf.depth, kf.intrinsics, kf.mask)
    if len(pts) < cfg.min_points:
        return Verdict(False, "too_few_points")
    pts = pts[:: max(1, len(pts) // 2000)]
    T = kf.T_object_camera
    d, _ = tree.query(pts @ T[:3, :3].T + T[:3, 3])
    explained = float(np.mean(d < cfg.max_surface_distance_fraction * max(model.diameter, 1e-3)))
    if explained < cfg.min_explained_share:
        return Verdict(False, "geometry", explained)
    agreement, count = colour_agreement(candidate, model, cfg.colour_tolerance, window_px=cfg.colour_window_px)
    guess = candidate.T_object_camera_guess
    # Rotation only: a drifting odometry's position is worse than its rotation (the flip is a turn).
    vouched = guess is not None and not deviates_from_guess(T, guess, np.inf, cfg.max_guess_deviation_deg)
    if not vouched and count >= cfg.min_colour_points and agreement < cfg.min_colour_agreement:
        return Verdict(False, "colour", explained, agreement)
    if candidate.registered and guess is not None and deviates_from_guess(
            T, guess, cfg.max_guess_deviation_m, cfg.max_guess_deviation_deg):
        return Verdict(False, "guess_deviation", explained, agreement)
    return Verdict(True, "accepted", explained, agreement)
