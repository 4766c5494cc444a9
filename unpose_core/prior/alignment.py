"""Metric alignment of a multi-view prior to the observation, and its views as virtual keyframes.

Paper Sec. 3.1. The prior's views carry geometry in their own frames, known up to a similarity for
diffusion backends (``PriorViewsResult.metric`` False) or metric already (the embedded prior). With
the observed cloud P0 (input camera frame, metres):

1. Assemble the prior's cloud in the (prior's) input frame from each view's points and ``T_input_view``.
2. Scale: ``s = sqrt((l1 + l2)(P0) / (l1 + l2)(V0))`` from the two largest PCA eigenvalues of P0 and
   of the prior's *view-0* cloud V0. P0 is one side of the object only, so it must be compared with
   the prior's rendering of that same side: the full prior cloud has the whole depth extent, P0 only
   a surface patch, and their spectra differ by shape, not by scale. The smallest eigenvalue of a
   surface patch (its depth spread) is noise- and relief-dominated, so only the two lateral ones
   are used; summing them is stable when the two are close and PCA axes swap. Then the centroids
   are matched (offset).
3. Rigid ICP (Open3D, point-to-plane on P0's normals, coarse to fine) of V0 onto P0, then an optional
   similarity ICP step (point-to-point with scaling) whose scale change is bounded.
4. Confidence from the variance (see :func:`certainty`): ``C = exp(-Var / C_hat)`` with
   ``C_hat = certainty_sigma_m^2`` (m^2). The paper prints ``C = exp(C_hat / Var)``, which exceeds 1 and
   grows with the variance; a weight must fall as the variance grows, from 1 at ``Var = 0``, so we use
   the Gaussian-likelihood form (``C = e^-1`` at one ``certainty_sigma_m`` of depth standard deviation).
5. Emit :class:`VirtualKeyframe` s (metric orthographic depth, certainty, pose).

A bad alignment (low ICP fitness or coverage, scale out of range) gives ``ok = False`` with a reason
and no keyframes: the caller then maps from the observation alone rather than fusing a wrong prior.

Object frame: ``T_input_object`` is the input camera frame translated to the aligned object centre
(axes parallel to the input camera's). Callers that prefer another object frame re-anchor with
``T_newobject_object @ keyframe.T_object_camera``; ``T_input_view`` is kept for that.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

import numpy as np
from scipy.spatial import cKDTree

from unpose_core._open3d import o3d
from unpose_core.prior.interface import view_zero_rotation

if TYPE_CHECKING:
    from unpose_core.interfaces import CameraIntrinsics, Float32Array, FloatArray, UInt8Array
    from unpose_core.prior.interface import BoolArray, OrthographicCamera, PriorView, PriorViewsResult

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class AlignmentConfig:
    """Metric alignment and certainty of the prior's views."""

    estimate_scale: Literal["auto", "always", "never"] = "auto"
    """PCA scale: ``auto`` only for non-metric priors."""
    pca_density_cells: float = 10.0
    """PCA weights points by inverse projected density, counted within RMS radius / this (own units)."""
    icp_method: Literal["point_to_plane", "point_to_point"] = "point_to_point"
    """Rigid ICP error. Point-to-plane converges faster but its normal equations are singular on
    surfaces that slide along themselves (a cylinder's mantle seen from the side) and can diverge."""
    icp_distances: tuple[float, ...] = (0.2, 0.08, 0.03)
    """Correspondence distances of the coarse-to-fine ICP stages, fractions of P0's RMS radius."""
    icp_iterations: int = 30
    """ICP iterations per stage."""
    refine_scale: bool = True
    """Finish with a similarity (point-to-point with scaling) ICP stage for non-metric priors."""
    max_refine_scale_change: float = 0.15
    """The similarity stage may change the scale by at most this fraction (else it is discarded)."""
    fitness_tol_m: float = 0.004
    """A prior point fits P0 within ``max(fitness_tol_m, fitness_tol_fraction * radius)``, metres."""
    fitness_tol_fraction: float = 0.03
    """See ``fitness_tol_m``; radius = P0's RMS radius."""
    min_fitness: float = 0.6
    """Least share of V0's points that must fit P0."""
    min_coverage: float = 0.5
    """Least share of P0's points that V0 must cover (same tolerance)."""
    metric_scale_range: tuple[float, float] = (0.7, 1.4)
    """Allowed scale of a metric prior."""
    size_range_m: tuple[float, float] = (0.01, 1.5)
    """Allowed diameter of the aligned prior cloud, metres."""
    certainty_sigma_m: float = 0.01
    """Depth standard deviation at which C = 1/e; C_hat = this^2 (m^2)."""
    color_certainty_sigma: float | None = None
    """If set, colour variance (colour/255)^2 also lowers C: ``exp(-Var_c / sigma_c^2)``; None = ignore."""
    max_points: int = 20_000
    """At most this many points of P0 and of V0 for ICP and fitness (even stride; PCA uses all)."""
    min_points: int = 50
    """Fewer view-0 or observed points than this: not ok."""


@dataclass(frozen=True)
class VirtualKeyframe:
    """One aligned prior view, ready for mapping (its fields mirror ``gaussians.mapping.Keyframe``)."""

    keyframe_id: int
    """Unique per object; virtual and real keyframes share the id space."""
    azimuth_deg: float
    """Azimuth of the view relative to the input view."""
    color: UInt8Array
    """(256, 256, 3) RGB."""
    depth: Float32Array
    """(256, 256) metric orthographic depth along the view axis, metres, 0 = none."""
    mask: BoolArray
    """(256, 256) foreground."""
    certainty: Float32Array
    """(256, 256) C in [0, 1] (on the background too: certainty of the silhouette)."""
    variance: Float32Array
    """(256, 256) metric depth variance, m^2."""
    camera: OrthographicCamera
    """Metric orthographic projection (``camera.extent`` metres = ``Keyframe.msg`` ortho_extent)."""
    intrinsics: CameraIntrinsics
    """``camera`` as intrinsics, fx = fy pixels per metre (the mapping's orthographic convention)."""
    T_input_view: FloatArray
    """(4, 4) view camera pose in the input camera frame, metric."""
    T_object_camera: FloatArray
    """(4, 4) view camera pose in the object frame (``AlignmentResult.T_input_object``)."""
    is_virtual: bool = True
    """Always True: a prior view."""
    orthographic: bool = True
    """Always True: orthographic projection."""


@dataclass(frozen=True)
class AlignmentResult:
    """Outcome of :func:`align_prior`."""

    ok: bool
    """False when the prior must not be fused (see ``reason``)."""
    reason: str
    """Why not ok; empty when ok."""
    scale: float
    """Metric scale applied to the prior's geometry."""
    T_input_prior: FloatArray
    """(4, 4) similarity ``[s R | t]`` mapping the prior's input frame into the input camera frame."""
    fitness: float
    """Share of V0's points within tolerance of P0 after alignment."""
    coverage: float
    """Share of P0's points within tolerance of V0 after alignment."""
    rmse_m: float
    """RMS distance of the fitting V0 points to P0, metres."""
    T_input_object: FloatArray
    """(4, 4) the object frame: input camera axes at the aligned object centre."""
    keyframes: tuple[VirtualKeyframe, ...] = ()
    """The aligned views (empty when not ok)."""
    points_input: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    """(N, 3) the aligned prior cloud from all views, input camera frame, metres."""
    colors_input: UInt8Array = field(default_factory=lambda: np.zeros((0, 3), np.uint8))
    """(N, 3) its RGB."""
    seconds: float = 0.0
    """Wall time."""


def view_cloud(view: PriorView, T: FloatArray | None = None) -> tuple[FloatArray, UInt8Array]:
    """Points (N, 3) of one view's foreground in the prior's input frame (or ``T @`` that), and colours."""
    valid = view.valid()
    pts = view.points_view()[valid] @ view.T_input_view[:3, :3].T + view.T_input_view[:3, 3]
    if T is not None:
        pts = pts @ T[:3, :3].T + T[:3, 3]
    return pts, view.color[valid]


def assemble_cloud(views: tuple[PriorView, ...], T: FloatArray | None = None) -> tuple[FloatArray, UInt8Array]:
    """Step 1: the prior's cloud from all views (see :func:`view_cloud`)."""
    parts = [view_cloud(v, T) for v in views]
    return np.concatenate([p for p, _ in parts]), np.concatenate([c for _, c in parts])


def certainty(variance: Float32Array, config: AlignmentConfig,
              color_variance: Float32Array | None = None) -> Float32Array:
    """Step 4: ``C = exp(-Var / C_hat)`` (times ``exp(-Var_c / sigma_c^2)`` if configured), in [0, 1]."""
    c = np.exp(-np.maximum(variance.astype(np.float64), 0.0) / config.certainty_sigma_m ** 2)
    if config.color_certainty_sigma is not None and color_variance is not None:
        c *= np.exp(-np.maximum(color_variance.astype(np.float64), 0.0) / config.color_certainty_sigma ** 2)
    return np.clip(c, 0.0, 1.0).astype(np.float32)


def _strided(points: FloatArray, n: int) -> FloatArray:
    return points[:: len(points) // n + 1] if len(points) > n else points


def _projected_spectrum(points: FloatArray, cells: float) -> FloatArray:
    """Eigenvalues (descending) of the covariance of ``points`` weighted to uniform projected density.

    A pinhole camera samples a surface with density ~ cos(incidence) / z^2 per area, an orthographic
    one with ~ cos(incidence): on oblique faces their spectra differ by several per cent. Weighting
    every point by the inverse of its neighbour count within RMS radius / ``cells`` in the plane
    across the ray to the centroid (each cloud in its own units) makes both uniform per projected
    area, which is how an orthographic view along that ray samples the surface.
    """
    c = points.mean(axis=0)
    radius = float(np.sqrt(((points - c) ** 2).sum(axis=1).mean()))
    xy = (points @ view_zero_rotation(c))[:, :2]
    counts = cKDTree(xy).query_ball_point(xy, r=radius / cells, return_length=True)
    w = 1.0 / np.maximum(counts, 1)
    w /= w.sum()
    mu = w @ points
    q = points - mu
    return np.sort(np.linalg.eigvalsh((q * w[:, None]).T @ q))[::-1]


def _pca_scale(P0: FloatArray, V0: FloatArray, cells: float) -> float:
    """Step 2: sqrt of the ratio of the sums of the two largest PCA eigenvalues (comparable weights)."""
    lp, lv = _projected_spectrum(P0, cells), _projected_spectrum(V0, cells)
    return float(np.sqrt(lp[:2].sum() / max(lv[:2].sum(), 1e-18)))


def _fit_stats(src: FloatArray, tree_dst: cKDTree, dst: FloatArray, tol: float) -> tuple[float, float, float]:
    d, _ = tree_dst.query(src, k=1)
    back, _ = cKDTree(src).query(dst, k=1)
    fit = d < tol
    rmse = float(np.sqrt(np.mean(d[fit] ** 2))) if fit.any() else float("inf")
    return float(fit.mean()), float((back < tol).mean()), rmse


def _icp(src: FloatArray, dst: FloatArray, radius: float, cfg: AlignmentConfig, refine_scale: bool) -> FloatArray:
    """Step 3: coarse-to-fine ICP of ``src`` onto ``dst``; returns the 4x4 (similarity if refined)."""
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(dst))
    target.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(16))
    target.orient_normals_towards_camera_location(np.zeros(3))
    reg = o3d.pipelines.registration
    est = (reg.TransformationEstimationPointToPlane() if cfg.icp_method == "point_to_plane"
           else reg.TransformationEstimationPointToPoint())
    criteria = reg.ICPConvergenceCriteria(max_iteration=cfg.icp_iterations)
    T = np.eye(4)
    for frac in cfg.icp_distances:
        T = reg.registration_icp(source, target, frac * radius, T, est, criteria).transformation
    if refine_scale:
        sim = reg.registration_icp(source, target, cfg.icp_distances[-1] * radius, T,
                                   reg.TransformationEstimationPointToPoint(with_scaling=True), criteria)
        s = float(np.cbrt(np.linalg.det(sim.transformation[:3, :3])))
        if abs(s - 1.0) <= cfg.max_refine_scale_change:
            T = np.asarray(sim.transformation)
        else:
            log.debug("similarity ICP wanted a scale change of %.3f; kept the rigid result", s)
    return np.asarray(T, dtype=np.float64)


@dataclass(frozen=True)
class _Fit:
    scale: float = float("nan")
    T: FloatArray = field(default_factory=lambda: np.eye(4))
    fitness: float = 0.0
    coverage: float = 0.0
    rmse: float = float("inf")


def _fail(reason: str, t0: float, fit: _Fit | None = None) -> AlignmentResult:
    log.info("prior alignment rejected: %s", reason)
    f = fit or _Fit()
    return AlignmentResult(ok=False, reason=reason, scale=f.scale, T_input_prior=f.T, fitness=f.fitness,
                           coverage=f.coverage, rmse_m=f.rmse, T_input_object=np.eye(4),
                           seconds=time.perf_counter() - t0)


def align_prior(result: PriorViewsResult, observed_points: FloatArray, config: AlignmentConfig | None = None,
                *, first_keyframe_id: int = 0) -> AlignmentResult:
    """Align the prior's views to the observed cloud P0 and emit them as virtual keyframes.

    Args:
        result: the prior's views.
        observed_points: (N, 3) P0, the observed object surface in the input camera frame, metres
            (e.g. :func:`unpose_core.geometry.pointcloud.backproject` of the masked depth).
        config: alignment settings.
        first_keyframe_id: id of the first virtual keyframe; the others follow in view order.

    """
    cfg = config or AlignmentConfig()
    t0 = time.perf_counter()
    P0_all = np.asarray(observed_points, dtype=np.float64)
    V0_all, _ = view_cloud(result.view(0.0))
    P0, V0 = _strided(P0_all, cfg.max_points), _strided(V0_all, cfg.max_points)
    if len(P0) < cfg.min_points or len(V0) < cfg.min_points:
        return _fail(f"too few points (observed {len(P0)}, prior view 0 {len(V0)})", t0)
    c_p = P0.mean(axis=0)
    radius = float(np.sqrt(((P0 - c_p) ** 2).sum(axis=1).mean()))
    # 2. scale and offset
    use_scale = cfg.estimate_scale == "always" or (cfg.estimate_scale == "auto" and not result.metric)
    s = _pca_scale(P0_all, V0_all, cfg.pca_density_cells) if use_scale else 1.0
    S0 = np.eye(4)
    S0[:3, :3] *= s
    if use_scale:
        S0[:3, 3] = P0_all.mean(axis=0) - s * V0_all.mean(axis=0)
    V0s = V0 @ S0[:3, :3].T + S0[:3, 3]
    tol = max(cfg.fitness_tol_m, cfg.fitness_tol_fraction * radius)
    tree = cKDTree(P0)
    # 3. ICP; a metric prior that already fits is left alone (ICP would only slide it along symmetries)
    fitness, cover, rmse = _fit_stats(V0s, tree, P0, tol)
    T_input_prior = S0
    if use_scale or fitness < cfg.min_fitness or cover < cfg.min_coverage:
        T_icp = _icp(V0s, P0, radius, cfg, cfg.refine_scale and use_scale)
        T_input_prior = T_icp @ S0
        V0a = V0 @ T_input_prior[:3, :3].T + T_input_prior[:3, 3]
        fitness, cover, rmse = _fit_stats(V0a, tree, P0, tol)
    scale = float(np.cbrt(np.linalg.det(T_input_prior[:3, :3])))
    pts, cols = assemble_cloud(result.views, T_input_prior)
    diameter = 2.0 * float(np.percentile(np.linalg.norm(pts - pts.mean(axis=0), axis=1), 99.0)) if len(pts) else 0.0
    fit = _Fit(scale, T_input_prior, fitness, cover, rmse)
    if fitness < cfg.min_fitness:
        return _fail(f"ICP fitness {fitness:.2f} < {cfg.min_fitness}", t0, fit)
    if cover < cfg.min_coverage:
        return _fail(f"prior covers {cover:.2f} of the observation < {cfg.min_coverage}", t0, fit)
    lo, hi = cfg.metric_scale_range
    if result.metric and not lo <= scale <= hi:
        return _fail(f"scale {scale:.3f} of a metric prior outside [{lo}, {hi}]", t0, fit)
    if not cfg.size_range_m[0] <= diameter <= cfg.size_range_m[1]:
        return _fail(f"aligned prior is {diameter:.3f} m across, outside {cfg.size_range_m}", t0, fit)
    # 5. virtual keyframes
    centre = T_input_prior[:3, :3] @ result.center_input + T_input_prior[:3, 3]
    T_input_object = np.eye(4)
    T_input_object[:3, 3] = centre
    T_object_input = np.linalg.inv(T_input_object)
    R_sim = T_input_prior[:3, :3] / scale
    keyframes = []
    for k, v in enumerate(result.views):
        T = np.eye(4)
        T[:3, :3] = R_sim @ v.T_input_view[:3, :3]
        T[:3, 3] = T_input_prior[:3, :3] @ v.T_input_view[:3, 3] + T_input_prior[:3, 3]
        depth = v.points_view()[..., 2] * scale if v.depth is None else v.depth * scale
        depth = np.where(v.valid(), depth, 0.0).astype(np.float32)
        var = (v.variance.astype(np.float64) * scale ** 2).astype(np.float32)
        cam = v.camera.scaled(scale)
        keyframes.append(VirtualKeyframe(
            keyframe_id=first_keyframe_id + k, azimuth_deg=v.azimuth_deg, color=v.color, depth=depth, mask=v.mask,
            certainty=certainty(var, cfg, v.color_variance), variance=var, camera=cam, intrinsics=cam.intrinsics(),
            T_input_view=T, T_object_camera=T_object_input @ T))
    log.debug("prior aligned: scale %.3f, fitness %.2f, coverage %.2f, rmse %.1f mm", scale, fitness, cover,
              rmse * 1e3)
    return AlignmentResult(ok=True, reason="", scale=scale, T_input_prior=T_input_prior, fitness=fitness,
                           coverage=cover, rmse_m=rmse, T_input_object=T_input_object, keyframes=tuple(keyframes),
                           points_input=pts, colors_input=cols, seconds=time.perf_counter() - t0)
