"""Rigid 3D-3D registration: weighted Kabsch and seeded RANSAC over point matches."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from unpose_core.backend.errors import BackendError

if TYPE_CHECKING:
    import numpy.typing as npt

    from unpose_core.interfaces import FloatArray


def kabsch(src: FloatArray, dst: FloatArray, weights: FloatArray | None = None) -> FloatArray:
    """4x4 ``T`` minimising ``sum w ||dst - T src||^2`` (Kabsch/Umeyama without scale)."""
    if len(src) != len(dst) or len(src) < 3:  # three points fix a rigid motion
        msg = f"kabsch needs >= 3 matched points, got {len(src)} and {len(dst)}"
        raise BackendError(msg)
    w = np.ones(len(src)) if weights is None else np.asarray(weights, np.float64)
    w = w / max(w.sum(), 1e-12)
    mu_s, mu_d = w @ src, w @ dst
    H = (src - mu_s).T @ ((dst - mu_d) * w[:, None])
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])  # no reflections
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, mu_d - R @ mu_s
    return T


@dataclass(frozen=True)
class RansacResult:
    """Outcome of :func:`ransac_rigid`."""

    T_dst_src: FloatArray
    """(4, 4) refit on the inliers (identity when it failed)."""
    inliers: npt.NDArray[np.bool_]
    """(N,) matches within the threshold of the final transform."""
    rmse: float
    """Root mean square inlier distance, metres (inf without inliers)."""
    iterations: int


def ransac_rigid(src: FloatArray, dst: FloatArray, threshold_m: float, *, iterations: int = 300,
                 confidence: float = 0.999, seed: int = 0, min_sample_spread_m: float = 1e-3) -> RansacResult:
    """Robust ``T_dst_src`` from putative matches ``src[i] <-> dst[i]`` (seeded, adaptive stop).

    Minimal samples of 3, scored by inlier count; the best is refit on its inliers twice (a refit can
    bring in more inliers). Also rejects degenerate (near-collinear) samples.
    """
    n = len(src)
    if n < 3:
        return RansacResult(np.eye(4), np.zeros(n, bool), float("inf"), 0)
    rng = np.random.default_rng(seed)
    thr2 = threshold_m**2
    best = np.zeros(n, bool)
    best_count = 0
    needed = iterations
    it = 0
    while it < min(needed, iterations):
        it += 1
        idx = rng.choice(n, 3, replace=False)
        a = src[idx]
        if np.linalg.norm(np.cross(a[1] - a[0], a[2] - a[0])) < min_sample_spread_m**2:
            continue
        T = kabsch(a, dst[idx])
        d2 = ((dst - (src @ T[:3, :3].T + T[:3, 3])) ** 2).sum(axis=1)
        inl = d2 < thr2
        c = int(inl.sum())
        if c > best_count:
            best, best_count = inl, c
            frac = c / n
            # Adaptive stop: enough iterations to draw an all-inlier sample with ``confidence``.
            p_good = max(frac**3, 1e-12)
            needed = int(np.ceil(np.log(1 - confidence) / np.log(max(1 - p_good, 1e-12)))) if p_good < 1 else 1
    if best_count < 3:
        return RansacResult(np.eye(4), np.zeros(n, bool), float("inf"), it)
    T = np.eye(4)
    for _ in range(2):
        T = kabsch(src[best], dst[best])
        d2 = ((dst - (src @ T[:3, :3].T + T[:3, 3])) ** 2).sum(axis=1)
        new = d2 < thr2
        if new.sum() < 3:
            break
        best = new
    d2 = ((dst - (src @ T[:3, :3].T + T[:3, 3])) ** 2).sum(axis=1)
    return RansacResult(T, best, float(np.sqrt(d2[best].mean())), it)


def pose_error(T_est: FloatArray, T_gt: FloatArray) -> tuple[float, float]:
    """Translation (metres) and rotation (degrees) between two poses."""
    dT = np.linalg.inv(T_gt) @ T_est
    cos = (np.trace(dT[:3, :3]) - 1.0) / 2.0
    t = float(np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3]))
    return t, float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
