"""Point-to-plane ICP of the observed (partial) cloud onto the (complete) model, one pose or many at once.

Observed -> model is the robust direction: every observed point has a true counterpart on a complete
model, while the model's far side has none in the observation. Correspondences come from the
model's closest-point table (:mod:`unpose_core.tracking.closest_point`), so one Gauss-Newton step
for H poses is a handful of array operations over (H, N) points, whatever H is: tracking refines
one pose, global registration all its hypotheses together.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from unpose_core.tracking.icp_kernels import icp_stage

if TYPE_CHECKING:
    from unpose_core.interfaces import FloatArray
    from unpose_core.tracking.types import ObjectModel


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
    weighted: bool = True
    """Multiply the robust weights by the model's per-point trust (False: every model point counts 1)."""
    max_points: int = 0
    """Observed points used (evenly strided); 0 = all given."""
    converged_rad: float = 1e-5
    """A pose whose step rotates less than this ..."""
    converged_m: float = 1e-6
    """... and moves less than this has converged and leaves the batch."""
    table_cells_per_diameter: int = 96
    """Resolution of the closest-point table (:mod:`unpose_core.tracking.closest_point`); a coarser one is
    several times faster where the correspondences need not be exact (registration's quick ICP)."""


@dataclass(frozen=True)
class IcpFit:
    """Refined poses of a batch and how well each fits."""

    T_camera_object: FloatArray
    """(H, 4, 4)."""
    fitness: FloatArray
    """(H,) share of observed points with a correspondence in the last stage."""
    rmse: FloatArray
    """(H,) RMS point-to-plane residual of those correspondences, metres."""


class ModelIcp:
    """ICP against one model (its closest-point table is the model's, built once per version)."""

    def __init__(self, model: ObjectModel, cfg: IcpConfig | None = None) -> None:
        """Take the model's table and weights."""
        self.cfg = cfg or IcpConfig()
        self.model = model
        self.diameter = max(model.diameter, 1e-3)
        self.table = model.closest_points(self.cfg.table_cells_per_diameter)
        self.weights = np.ones(len(model.points)) if model.weights is None else np.asarray(model.weights, np.float64)
        self._trust = self.weights if self.cfg.weighted else np.ones(len(model.points))
        self._normals = np.ascontiguousarray(model.normals, np.float64)

    def refine(self, points_camera: FloatArray, T_camera_object: FloatArray) -> tuple[FloatArray, float, float]:
        """Refined T_camera_object, fitness (share of observed points matched) and inlier RMSE."""
        fit = self.refine_many(points_camera, np.asarray(T_camera_object, np.float64)[None])
        return fit.T_camera_object[0], float(fit.fitness[0]), float(fit.rmse[0])

    def refine_many(self, points_camera: FloatArray, T_camera_object: FloatArray) -> IcpFit:
        """Refine (H, 4, 4) poses of the model against one observed cloud, all in one batch."""
        Q = np.asarray(points_camera, np.float64)
        if self.cfg.max_points and len(Q) > self.cfg.max_points:
            Q = Q[:: int(np.ceil(len(Q) / self.cfg.max_points))]
        T_oc = np.linalg.inv(np.asarray(T_camera_object, np.float64))
        H = len(T_oc)
        fitness, rmse = np.zeros(H), np.full(H, np.inf)
        if len(Q) < 6:
            return IcpFit(np.asarray(np.linalg.inv(T_oc), np.float64), fitness, rmse)
        for frac, iters in zip(self.cfg.distances, self.cfg.iterations, strict=True):
            dist = max(frac * self.diameter, self.cfg.min_distance_m)
            T_oc, fitness, rmse = icp_stage(Q, T_oc, self.table, self._normals, self._trust, dist,
                                            self.cfg.robust_fraction * dist * 2.0, iters, self.cfg.converged_rad,
                                            self.cfg.converged_m)
        return IcpFit(np.asarray(np.linalg.inv(T_oc), np.float64), fitness, rmse)

    def covariance(self, points_camera: FloatArray, T_camera_object: FloatArray, distance_m: float | None = None,
                   ) -> FloatArray:
        """6x6 covariance of ``T_camera_object`` from the point-to-plane fit, order (x y z rx ry rz).

        Gauss-Newton's ``sigma^2 (J^T W J)^-1`` with the perturbation ``exp(delta) T`` in the camera
        frame (``geometry_msgs/PoseWithCovariance``'s order); sigma^2 from the weighted residuals.
        Directions the surface does not constrain (a sphere's spin) come out large, as they should.
        """
        dist = distance_m if distance_m is not None else max(self.cfg.distances[-1] * self.diameter,
                                                             self.cfg.min_distance_m)
        T_oc = np.linalg.inv(T_camera_object)
        Y = points_camera @ T_oc[:3, :3].T + T_oc[:3, 3]
        _, j = self.table.query(Y, dist)
        ok = j >= 0
        if ok.sum() < 6:
            return np.diag([1.0] * 3 + [np.pi ** 2] * 3)
        R, t = T_camera_object[:3, :3], T_camera_object[:3, 3]
        p_c = self.model.points[j[ok]] @ R.T + t
        n_c = self.model.normals[j[ok]] @ R.T
        q = points_camera[ok]
        r = ((q - p_c) * n_c).sum(axis=1)
        w = self.weights[j[ok]]
        J = -np.concatenate([n_c, np.cross(p_c, n_c)], axis=1)
        H = (J * w[:, None]).T @ J
        sigma2 = float((w * r ** 2).sum() / max(w.sum() - 6.0, 1.0))
        # A direction the surface leaves free has (nearly) no information: keep it invertible and let
        # its variance come out huge, then cap every direction at 1 (m^2 or rad^2).
        H = H + 1e-9 * max(float(np.trace(H)) / 6.0, 1e-12) * np.eye(6)
        lam, V = np.linalg.eigh(sigma2 * np.linalg.inv(H))
        cov = (V * np.clip(lam, 0.0, 1.0)) @ V.T
        symmetric: FloatArray = 0.5 * (cov + cov.T)
        return symmetric

    def discrepancy(self, points_camera: FloatArray, T_camera_object: FloatArray) -> float:
        """Median distance of the observed points to the posed model, metres (health signal b)."""
        if len(points_camera) == 0:
            return float("inf")
        T_oc = np.linalg.inv(T_camera_object)
        d, _ = self.table.query(points_camera @ T_oc[:3, :3].T + T_oc[:3, 3])
        return float(np.median(d))
