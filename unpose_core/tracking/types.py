"""Records of the tracking stage: the object model it registers against and what one frame yields."""

from __future__ import annotations

import enum
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, TypeVar

import numpy as np

from unpose_core._open3d import o3d
from unpose_core.tracking.closest_point import ClosestPointConfig, ClosestPointTable

T = TypeVar("T")

if TYPE_CHECKING:
    from collections.abc import Callable, Hashable

    from unpose_core.gaussians.field import GaussianField
    from unpose_core.interfaces import FloatArray, UInt8Array


class TrackingState(enum.IntEnum):
    """Per-object state; the values are ``unpose_msgs/ObjectState.TRACKING_*``."""

    UNINITIALIZED = 0
    INITIALIZING = 1
    OK = 2
    LOST = 3
    RELOCALIZING = 4


@dataclass(frozen=True)
class ObjectModel:
    """Surface samples of one object's model in its own frame, as registration and ICP use them."""

    points: FloatArray
    """(N, 3) surface points, object frame, metres."""
    normals: FloatArray
    """(N, 3) unit outward normals (orientation is not relied on)."""
    colors: UInt8Array
    """(N, 3) RGB."""
    version: int = 0
    """Version of the field it was taken from (bumped by mapping)."""
    weights: FloatArray | None = None
    """(N,) trust in each point for ICP, in (0, 1]: 1 where a real frame measured the surface, less
    where only the prior guessed it; None = all 1."""

    @property
    def center(self) -> FloatArray:
        """Centroid of the points."""
        return self.points.mean(axis=0) if len(self.points) else np.zeros(3)

    @cached_property
    def _derived(self) -> dict[Hashable, object]:
        return {}

    def derived(self, key: Hashable, build: Callable[[], T]) -> T:
        """What ``build`` makes of this model, built once per model and key (the model is immutable).

        Registration, ICP and scoring keep their per-model precomputations here (closest-point
        tables, tensors), so a model shared by several of them is prepared once.
        """
        if key not in self._derived:
            self._derived[key] = build()
        return self._derived[key]  # type: ignore[return-value]

    def closest_points(self, cells_per_diameter: int = 96) -> ClosestPointTable:
        """The model's closest-point table at this resolution (built on first use, then shared)."""
        return self.derived(("closest_points", cells_per_diameter), lambda: ClosestPointTable(
            self.points, self.diameter, ClosestPointConfig(cells_per_diameter=cells_per_diameter)))

    @cached_property
    def diameter(self) -> float:
        """Largest extent of the axis-aligned box's diagonal, metres (robust to a few outliers)."""
        if len(self.points) < 2:
            return 0.0
        lo, hi = np.percentile(self.points, [0.5, 99.5], axis=0)
        return float(np.linalg.norm(hi - lo))

    @classmethod
    def from_points(cls, points: FloatArray, colors: UInt8Array | None = None, *, version: int = 0,
                    voxel_m: float | None = None, max_points: int = 6000) -> ObjectModel:
        """Thin ``points`` (voxel grid, default 1/60 of the diameter) and estimate normals."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        cols = np.full((len(pts), 3), 128, np.uint8) if colors is None else np.asarray(colors, np.uint8).reshape(-1, 3)
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        pcd.colors = o3d.utility.Vector3dVector(cols.astype(np.float64) / 255.0)
        if len(pts) == 0:
            return cls(pts, np.zeros((0, 3)), cols, version)
        extent = float(np.linalg.norm(np.ptp(pts, axis=0)))
        voxel = voxel_m if voxel_m is not None else max(extent / 60.0, 1e-4)
        pcd = pcd.voxel_down_sample(voxel)
        while len(pcd.points) > max_points:
            voxel *= 1.25
            pcd = pcd.voxel_down_sample(voxel)
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4.0 * voxel, max_nn=30))
        # Point normals away from the centroid: right for the mostly convex objects a gripper takes.
        p = np.asarray(pcd.points)
        n = np.asarray(pcd.normals)
        flip = ((p - p.mean(axis=0)) * n).sum(axis=1) < 0
        n[flip] *= -1.0
        return cls(p.copy(), n.copy(), np.round(np.asarray(pcd.colors) * 255.0).astype(np.uint8), version)

    @classmethod
    def from_field(cls, gaussian_field: GaussianField, *, version: int = 0, min_opacity: float = 0.5,
                   max_points: int = 6000) -> ObjectModel:
        """Centres of the field's opaque Gaussians."""
        pts, cols = gaussian_field.point_cloud(min_opacity)
        return cls.from_points(pts, cols, version=version, max_points=max_points)


@dataclass(frozen=True)
class TrackResult:
    """The outcome of one frame for one object."""

    T_camera_object: FloatArray | None
    """(4, 4) estimate; None when the object could not be located (no usable observation)."""
    state: TrackingState
    """State after this frame."""
    score: float
    """Render-and-compare score in [0, 1] (1 = every observed pixel explained, no free-space violation)."""
    inlier_ratio: float
    """Share of observed object pixels whose depth the model explains within tolerance (health a)."""
    discrepancy_m: float
    """Median distance of the observed cloud to the posed model, metres (health b)."""
    registered: bool = False
    """True when this frame ran global registration (first frame or relocalization)."""
    seconds: float = 0.0
    """Wall time of the frame."""
    reason: str = ""
    """Why the state is not OK, for logs."""
    covariance: FloatArray | None = None
    """(6, 6) covariance of the pose, order (x y z rx ry rz), m^2 / rad^2 (PoseWithCovariance's);
    None when there is no estimate."""
