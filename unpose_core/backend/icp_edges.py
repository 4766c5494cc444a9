"""Geometric pose-graph edges: point-to-plane ICP between two keyframes' depth clouds.

Feature matches vanish between views 20-60 deg apart on small objects (SIFT finds none on LM-O's
references), but the views' depth still overlaps. ICP between the two clouds, started from the
current relative pose, gives the overlap's nearest-neighbour pairs; they become an :class:`Edge`
with the target's normals, so the pose graph scores them point-to-plane (a neighbour pair lies on the
same surface, not at the same point). A prior (virtual) view's cloud is its certainty-weighted depth:
each pair carries the prior's certainty at its pixels, so the graph trusts uncertain prior surface
less, as it does for feature matches.

An edge is made only when the fit is trustworthy: enough of the new view overlaps the other, the
residual is small, the fit moved the view by less than a gross-error bound, and the pairs are not
one plane (which slides on itself in three directions).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from unpose_core._open3d import o3d
from unpose_core.backend.pose_graph import Edge
from unpose_core.backend.rigid import pose_error
from unpose_core.backend.views import View

if TYPE_CHECKING:
    import numpy.typing as npt

    from unpose_core.backend.views import KeyframeLike
    from unpose_core.interfaces import FloatArray

    IntArray = npt.NDArray[np.int64]


@dataclass(frozen=True)
class IcpEdgeConfig:
    """When and how keyframes are joined by ICP."""

    enabled: bool = False
    """Off by default: on LM-O (N = 16, setting "estimated", per-frame, 6 seeds) they lowered the mean
    ADD AUC by 3.3, and with known reference poses they pull correct references off (README,
    "Geometric pose-graph edges")."""
    neighbours: int = 3
    """ICP edges from a new keyframe to this many keyframes (real or prior) closest in viewing direction."""
    to_prior_views: bool = True
    """Also join real keyframes to the prior's views (their certainty-weighted depth)."""
    to_model: bool = True
    """Also join each new real keyframe to the current model (a fixed node), at its tracked pose, with
    the model's per-point trust as certainty: the tracking measurement, weighed against the edges
    to the other keyframes."""
    model_distance_m: float = 0.006
    """Pairs between a keyframe and the model: the model's closest point within this distance."""
    max_angle_deg: float = 60.0
    """No edge to a keyframe whose viewing direction differs by more (too little overlap)."""
    voxel_m: float = 0.003
    """Clouds are thinned to one point per voxel of this size."""
    erode_px: int = 2
    """Mask pixels this close to the silhouette are left out (mixed depth at the boundary)."""
    distances_m: tuple[float, ...] = (0.012, 0.006, 0.004)
    """Correspondence distance of each ICP stage, coarse to fine; the last one makes the edge's pairs."""
    huber_m: float = 0.0
    """Huber threshold of the ICP's point-to-plane distances, metres (0: plain least squares)."""
    iterations: int = 30
    """ICP iterations per stage."""
    min_overlap: float = 0.7
    """Fraction of the new view's points paired at the last stage (Open3D's fitness). On LM-O's
    references, fits started at the true relative pose drifted 5-9 deg away below about 0.7
    (occlusion and noise dominate a small overlap) and 1-3 deg above it."""
    max_rmse_m: float = 0.003
    """Largest RMS point-to-point distance of the pairs at the fit."""
    max_correction_deg: float = 10.0
    """A fit that turns the relative pose by more than this from the current estimate is a gross error."""
    max_correction_m: float = 0.02
    """A fit that moves the new view's points by more than this (RMS) is a gross error too."""
    degenerate_ratio: float = 1e-4
    """Smallest over largest eigenvalue of a whole cloud's 6x6 point-to-plane information (rotation
    scaled by the cloud's size) below which ICP is not even tried: one plane (about 0) makes Open3D's
    solve singular and the fit diverges."""
    min_information_ratio: float = 5e-3
    """The same ratio over the edge's pairs: below it a direction is only weakly held (two faces of a
    box: 5e-4; LM-O's small, smooth ape views: 1-5e-3, whose fits were 3-7 deg off) and the edge is
    left out."""
    max_pairs: int = 300
    """Pairs kept per edge, spread evenly over the overlap (the graph's per-edge cost is linear in it)."""


@dataclass(frozen=True)
class KeyframeCloud:
    """One keyframe's thinned depth cloud in its camera frame, with normals and certainty."""

    points: FloatArray
    """(N, 3) metres, camera frame."""
    normals: FloatArray
    """(N, 3) unit normals."""
    certainty: FloatArray
    """(N,) the prior's certainty at each point's pixel (1 for real frames)."""

    def __len__(self) -> int:
        """Number of points."""
        return len(self.points)

    def as_open3d(self) -> o3d.geometry.PointCloud:
        """The cloud as Open3D's legacy point cloud (points and normals)."""
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.points))
        pc.normals = o3d.utility.Vector3dVector(self.normals)
        return pc


def keyframe_cloud(keyframe: KeyframeLike | View, cfg: IcpEdgeConfig | None = None) -> KeyframeCloud | None:
    """The keyframe's masked depth lifted, thinned and with normals; None when it has too few points."""
    cfg = cfg or IcpEdgeConfig()
    view = keyframe if isinstance(keyframe, View) else View.from_keyframe(keyframe)
    mask = view.mask & (view.depth > 0)
    if cfg.erode_px > 0:
        size = 2 * cfg.erode_px + 1
        mask = cv2.erode(mask.astype(np.uint8), np.ones((size, size), np.uint8)).astype(bool)
    v, u = np.nonzero(mask)
    if len(u) < 30:
        return None
    uv = np.stack([u, v], axis=1).astype(np.float64)
    pts, ok = view.lift(uv)
    pts, certainty = pts[ok], view.certainty_at(uv[ok])
    # one point per voxel: the first in pixel order, which keeps its own pixel's certainty
    _, first = np.unique(np.floor(pts / cfg.voxel_m).astype(np.int64), axis=0, return_index=True)
    first.sort()
    pts, certainty = pts[first], certainty[first]
    if len(pts) < 30:
        return None
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4 * cfg.voxel_m, max_nn=30))
    normals = np.asarray(pc.normals)
    good = np.isfinite(normals).all(axis=1) & (np.linalg.norm(normals, axis=1) > 0.5)
    return KeyframeCloud(pts[good], normals[good], certainty[good])


@dataclass(frozen=True)
class IcpFitReport:
    """Why an ICP edge was made or not (for logs and tests)."""

    edge: Edge | None
    reason: str
    overlap: float
    rmse_m: float
    correction_deg: float
    correction_m: float


MODEL_NODE = -1
"""Pose-graph node of the current model: the object frame itself (identity, fixed)."""


def model_edge(keyframe_id: int, cloud: KeyframeCloud, T_object_camera: FloatArray, model_points: FloatArray,
               model_normals: FloatArray, model_weights: FloatArray | None, cfg: IcpEdgeConfig | None = None,
               ) -> Edge | None:
    """Edge (model, keyframe): the keyframe's points paired with the model's closest points at its pose.

    The model is already what the keyframe was tracked against, so these pairs hold the keyframe
    where tracking put it, with the weight of the overlap and the model's trust in each point.
    """
    cfg = cfg or IcpEdgeConfig()
    from scipy.spatial import cKDTree  # noqa: PLC0415  (only this edge needs it)

    p_obj = cloud.points @ T_object_camera[:3, :3].T + T_object_camera[:3, 3]
    dist, idx = cKDTree(model_points).query(p_obj, distance_upper_bound=cfg.model_distance_m)
    ok = np.isfinite(dist)
    if ok.sum() < max(30, cfg.min_overlap * len(cloud) * 0.5):
        return None
    src, tgt = _spread(np.nonzero(ok)[0], idx[ok], cfg.max_pairs)
    trust = np.ones(len(tgt)) if model_weights is None else np.asarray(model_weights, np.float64)[tgt]
    return Edge(MODEL_NODE, keyframe_id, model_points[tgt], cloud.points[src], np.ones(len(src)),
                trust * cloud.certainty[src], np.asarray(T_object_camera, np.float64), kind="icp",
                normals_i=model_normals[tgt])


def _spread(src: IntArray, tgt: IntArray, max_pairs: int) -> tuple[IntArray, IntArray]:
    """At most ``max_pairs`` of the pairs, evenly spread over them (deterministic)."""
    if len(src) <= max_pairs:
        return src, tgt
    keep = np.linspace(0, len(src) - 1, max_pairs).round().astype(np.int64)
    return src[keep], tgt[keep]


def _information_ratio(X: FloatArray, n: FloatArray) -> float:
    """Smallest / largest eigenvalue of ``sum J^T J``, ``J = [X x n / size, n]`` (point-to-plane)."""
    size = float(np.linalg.norm(np.ptp(X, axis=0))) or 1.0
    J = np.concatenate([np.cross(X - X.mean(axis=0), n) / size, n], axis=1)
    w = np.linalg.eigvalsh(J.T @ J)
    return float(w[0] / max(w[-1], 1e-300))


def _fit(cloud_i: KeyframeCloud, cloud_j: KeyframeCloud, T_init: FloatArray, cfg: IcpEdgeConfig,
         ) -> tuple[FloatArray, IntArray, float]:
    """Open3D's point-to-plane ICP of cloud j onto cloud i, coarse to fine: (T_i_j, pairs (src, tgt), rmse)."""
    reg = o3d.pipelines.registration
    estimation = (reg.TransformationEstimationPointToPlane(reg.HuberLoss(k=cfg.huber_m)) if cfg.huber_m > 0
                  else reg.TransformationEstimationPointToPlane())
    criteria = reg.ICPConvergenceCriteria(max_iteration=cfg.iterations)
    target, source = cloud_i.as_open3d(), cloud_j.as_open3d()
    T, pairs, rmse = T_init, np.zeros((0, 2), np.int64), float("inf")
    for distance in cfg.distances_m:
        result = reg.registration_icp(source, target, distance, T, estimation, criteria)
        T = np.asarray(result.transformation)
        pairs = np.asarray(result.correspondence_set, dtype=np.int64).reshape(-1, 2)
        rmse = float(result.inlier_rmse) if len(pairs) else float("inf")
    return T, pairs, rmse


def _refusal(cloud_i: KeyframeCloud, cloud_j: KeyframeCloud, T: FloatArray, T_init: FloatArray, pairs: IntArray,
             rmse: float, cfg: IcpEdgeConfig) -> tuple[str | None, float, float, float]:
    """Why the fit must not become an edge (None: it may), its overlap and how far it moved (deg, m RMS)."""
    overlap = len(pairs) / max(len(cloud_j), 1)
    _, dr = pose_error(T, T_init)
    # how far the fit moved the view's surface (the relative pose's translation would also count
    # a small turn about the object as a large shift of the far-away camera)
    moved = cloud_j.points @ (T[:3, :3] - T_init[:3, :3]).T + (T[:3, 3] - T_init[:3, 3])
    dt = float(np.sqrt((moved**2).sum(axis=1).mean()))
    why = None
    if overlap < cfg.min_overlap:
        why = f"overlap {overlap:.2f} < {cfg.min_overlap:.2f}"
    elif rmse > cfg.max_rmse_m:
        why = f"rmse {rmse * 1e3:.1f} mm > {cfg.max_rmse_m * 1e3:.1f} mm"
    elif dr > cfg.max_correction_deg or dt > cfg.max_correction_m:
        why = f"moved {dr:.1f} deg / {dt * 1e3:.0f} mm (RMS) from the estimate"
    else:
        ratio = _information_ratio(cloud_i.points[pairs[:, 1]], cloud_i.normals[pairs[:, 1]])
        if ratio < cfg.min_information_ratio:
            why = f"degenerate overlap (information ratio {ratio:.1e})"
    return why, overlap, dr, dt


def icp_edge(i: int, cloud_i: KeyframeCloud, T_object_i: FloatArray, j: int, cloud_j: KeyframeCloud,
             T_object_j: FloatArray, cfg: IcpEdgeConfig | None = None) -> IcpFitReport:
    """Fit cloud j onto cloud i from the current poses; the edge (i, j) when the fit is trustworthy."""
    cfg = cfg or IcpEdgeConfig()
    T_init = np.linalg.inv(T_object_i) @ T_object_j
    for cloud in (cloud_i, cloud_j):  # point-to-plane ICP on a lone plane is singular (it diverges)
        ratio = _information_ratio(cloud.points, cloud.normals)
        if ratio < cfg.degenerate_ratio:
            return IcpFitReport(None, f"degenerate cloud (information ratio {ratio:.1e})", 0.0, float("nan"),
                                0.0, 0.0)
    T, pairs, rmse = _fit(cloud_i, cloud_j, T_init, cfg)
    why, overlap, dr, dt = _refusal(cloud_i, cloud_j, T, T_init, pairs, rmse, cfg)
    if why is not None:
        return IcpFitReport(None, why, overlap, rmse, dr, dt)
    src, tgt = _spread(pairs[:, 0], pairs[:, 1], cfg.max_pairs)
    certainty = cloud_i.certainty[tgt] * cloud_j.certainty[src]
    edge = Edge(i, j, cloud_i.points[tgt], cloud_j.points[src], np.ones(len(src)), certainty, T, kind="icp",
                normals_i=cloud_i.normals[tgt])
    return IcpFitReport(edge, f"{len(src)} pairs, overlap {overlap:.2f}, rmse {rmse * 1e3:.1f} mm", overlap, rmse,
                        dr, dt)
