"""Point-to-plane ICP of the observed (partial) cloud onto the (complete) model.

Observed -> model is the robust direction: every observed point has a true counterpart on a complete
model, while the model's far side has none in the observation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from unpose_core._open3d import o3d
from unpose_core.interfaces import FloatArray
from unpose_core.tracking.types import ObjectModel

reg = o3d.pipelines.registration


@dataclass(frozen=True)
class IcpConfig:
    """Coarse-to-fine stages of the refinement ICP."""

    distances: tuple[float, ...] = (0.12, 0.05, 0.02)
    """Correspondence distance of each stage, fractions of the model's diameter ..."""
    min_distance_m: float = 0.004
    """... but at least this, metres (sensor noise)."""
    iterations: tuple[int, ...] = (15, 15, 10)
    """Iterations per stage."""
    robust_fraction: float = 0.5
    """Tukey kernel width as a fraction of each stage's distance."""


class ModelIcp:
    """ICP against one model (its Open3D cloud built once)."""

    def __init__(self, model: ObjectModel, cfg: IcpConfig | None = None) -> None:
        """Index the model."""
        self.cfg = cfg or IcpConfig()
        self.model = model
        self.target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(model.points))
        self.target.normals = o3d.utility.Vector3dVector(model.normals)
        self.diameter = max(model.diameter, 1e-3)

    def refine(self, points_camera: FloatArray, T_camera_object: FloatArray) -> tuple[FloatArray, float, float]:
        """Refined T_camera_object, fitness (share of observed points matched) and inlier RMSE."""
        src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_camera))
        T_oc = np.linalg.inv(T_camera_object)
        fitness, rmse = 0.0, float("inf")
        for frac, iters in zip(self.cfg.distances, self.cfg.iterations, strict=True):
            dist = max(frac * self.diameter, self.cfg.min_distance_m)
            est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=self.cfg.robust_fraction * dist * 2.0))
            res = reg.registration_icp(src, self.target, dist, T_oc, est,
                                       reg.ICPConvergenceCriteria(max_iteration=iters))
            T_new = np.asarray(res.transformation)
            if not np.all(np.isfinite(T_new)):
                break
            T_oc, fitness, rmse = T_new, float(res.fitness), float(res.inlier_rmse)
        return np.linalg.inv(T_oc), fitness, rmse

    def discrepancy(self, points_camera: FloatArray, T_camera_object: FloatArray) -> float:
        """Median distance of the observed points to the posed model, metres (health signal b)."""
        src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_camera))
        src.transform(np.linalg.inv(T_camera_object))
        d = np.asarray(src.compute_point_cloud_distance(self.target))
        return float(np.median(d)) if len(d) else float("inf")
