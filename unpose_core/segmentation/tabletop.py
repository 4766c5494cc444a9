"""The tabletop segmenter: support plane, clusters above it, stable ids, one label image per frame.

Per frame (depth in metres and the intrinsics; colour is not needed):

1. the working volume: depth within ``volume.min_depth_m``..``max_depth_m`` (and optionally a box);
2. the support plane by RANSAC on every ``plane.stride_px``-th pixel, the previous frame's plane
   tried as one more hypothesis, refined by least squares on its inliers; while the previous
   frame's plane keeps its support it is only refitted (:func:`follow_plane`), with a full search
   every ``plane.search_every`` frames;
3. the table's outline: the convex hull of the largest connected region of plane inliers;
4. the object points: full-resolution pixels between ``plane.distance_m`` and ``plane.max_height_m``
   above the plane whose foot is on the table, so the table itself, the floor and the room beyond
   it never become clusters;
5. Euclidean clustering of those points (:func:`voxel_components`), clusters under
   ``cluster.min_pixels`` or over ``cluster.max_extent_m`` dropped;
6. ids from :class:`IdTracker`, written into a uint16 label image (0 = background).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from unpose_core.segmentation.clusters import voxel_components
from unpose_core.segmentation.config import SegmenterConfig
from unpose_core.segmentation.errors import SegmentationError
from unpose_core.segmentation.plane import follow_plane, plane_basis, project, ransac_plane, table_outline
from unpose_core.segmentation.records import SegmentationResult, SegmentedObject, SupportPlane
from unpose_core.segmentation.tracking_ids import IdTracker

if TYPE_CHECKING:
    import numpy.typing as npt

    from unpose_core.interfaces import CameraIntrinsics, Float32Array, FloatArray
    from unpose_core.segmentation.tracking_ids import Assignment


class TabletopSegmenter:
    """Instance labels of the objects on a table from depth alone (see the module docstring).

    Stateful: it keeps the previous plane and the tracked ids. :meth:`reset` forgets both (a jump in
    time, a new scene).
    """

    def __init__(self, config: SegmenterConfig | None = None) -> None:
        """Build the segmenter; ``config`` None = the defaults."""
        self.config = config or SegmenterConfig()
        self.ids = IdTracker(self.config.ids)
        self.frames = 0
        """Frames segmented since the start."""
        self._rng = np.random.default_rng(self.config.plane.seed)
        self._plane: SupportPlane | None = None
        self.plane_searches = 0
        """Frames whose plane came from a full search (the others followed the previous frame's plane)."""
        self._since_search = 0
        self._rays_for: tuple[int, int, float, float, float, float] | None = None
        self._rays: Float32Array = np.zeros((0, 0, 2), dtype=np.float32)

    def reset(self) -> None:
        """Forget the previous plane and every tracked object (ids are not reused)."""
        self._plane = None
        self.ids.reset()

    def _ray_factors(self, intr: CameraIntrinsics) -> Float32Array:
        """(H, W, 2): x/z and y/z of each pixel's ray, cached per intrinsics."""
        key = (intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy)
        if key != self._rays_for:
            u = (np.arange(intr.width, dtype=np.float32) - intr.cx) / intr.fx
            v = (np.arange(intr.height, dtype=np.float32) - intr.cy) / intr.fy
            self._rays = np.stack(np.broadcast_arrays(u[None, :], v[:, None]), axis=-1).astype(np.float32)
            self._rays_for = key
        return self._rays

    def _in_volume(self, depth: Float32Array, rays: Float32Array) -> npt.NDArray[np.bool_]:
        vol = self.config.volume
        with np.errstate(invalid="ignore"):
            valid = np.isfinite(depth) & (depth >= vol.min_depth_m) & (depth <= vol.max_depth_m)
        if vol.use_box:
            lo, hi = vol.box_min_m, vol.box_max_m
            x, y = rays[..., 0] * depth, rays[..., 1] * depth
            valid &= (x >= lo[0]) & (x <= hi[0]) & (y >= lo[1]) & (y <= hi[1]) & (depth >= lo[2]) & (depth <= hi[2])
        return valid

    def _support_plane(self, samples: FloatArray) -> SupportPlane | None:
        """The dominant plane, then (``plane.highest``) a higher parallel plane big enough to be the table.

        A higher plane replaces the first one when it holds ``plane.upper_fraction`` of the samples, lies
        ``plane.min_table_step_m`` or more above it (higher than an object's lid) and its inliers span
        more than ``plane.min_table_extent_m`` (wider than an object's top).
        """
        cfg = self.config.plane
        if self._plane is not None and self._since_search + 1 < max(cfg.search_every, 1):
            kept = follow_plane(samples, self._plane, cfg)
            if kept is not None:
                self._since_search += 1
                return kept
        self.plane_searches += 1
        self._since_search = 0
        plane = ransac_plane(samples, cfg, self._rng, self._plane)
        for _ in range(1 if cfg.highest else 0):  # one step up: floor -> table, not table -> box lid
            if plane is None:
                break
            upper = samples[plane.height(samples) > 2 * cfg.distance_m]
            needed = round(cfg.upper_fraction * len(samples))
            if len(upper) < max(needed, 3):
                break
            higher = ransac_plane(upper, cfg, self._rng, parallel_to=plane.normal, min_inliers=needed)
            if higher is None:
                break
            on = upper[np.abs(higher.height(upper)) < cfg.distance_m]
            step = float(np.median(plane.height(on)))
            spread = np.percentile(project(on, plane_basis(higher.normal)), [2, 98], axis=0)
            if step < cfg.min_table_step_m or (spread[1] - spread[0]).max() <= cfg.min_table_extent_m:
                break
            plane = SupportPlane(higher.normal, higher.offset, len(on) / len(samples))
        return plane

    def segment(self, depth: Float32Array, intrinsics: CameraIntrinsics) -> SegmentationResult:
        """Segment one (H, W) float32 depth image in metres (0 or NaN = no measurement)."""
        t0 = time.perf_counter()
        if depth.ndim != 2 or depth.shape != (intrinsics.height, intrinsics.width):
            msg = (f"depth is {'x'.join(map(str, depth.shape[::-1]))} but the camera is "
                   f"{intrinsics.width}x{intrinsics.height}")
            raise SegmentationError(msg)
        depth = depth.astype(np.float32, copy=False)
        self.frames += 1
        cfg = self.config
        rays = self._ray_factors(intrinsics)
        valid = self._in_volume(depth, rays)
        s = max(1, cfg.plane.stride_px)
        grid = np.concatenate([rays[::s, ::s] * depth[::s, ::s, None], depth[::s, ::s, None]], axis=-1)
        grid = grid.astype(np.float64)
        grid_valid = valid[::s, ::s]
        plane = self._support_plane(grid[grid_valid])
        self._plane = plane
        outline = None
        if plane is not None and cfg.plane.within_table:
            outline = table_outline(grid, grid_valid, plane, cfg.plane.distance_m, cfg.plane.hull_margin_m)
        t_plane = time.perf_counter()
        h, w = depth.shape
        c = max(1, cfg.cluster.stride_px)
        samples = depth[::c, ::c].shape
        cluster_of_sample = np.zeros(samples[0] * samples[1], dtype=np.int64)
        found = _Clusters.empty()
        above_table = np.zeros_like(valid)
        if plane is not None:
            n = plane.normal.astype(np.float32)
            with np.errstate(invalid="ignore"):
                height = (rays[..., 0] * n[0] + rays[..., 1] * n[1] + n[2]) * depth + np.float32(plane.offset)
                above_table = valid & (height > cfg.plane.distance_m) & (height < cfg.plane.max_height_m)
            index = np.flatnonzero(above_table[::c, ::c])
            z = depth[::c, ::c].reshape(-1)[index].astype(np.float64)
            sample_rays = rays[::c, ::c].reshape(-1, 2)[index]
            points = np.stack([sample_rays[:, 0] * z, sample_rays[:, 1] * z, z], axis=1)
            if outline is not None:
                on_table = outline.contains(points)
                index, points = index[on_table], points[on_table]
            found = self._clusters(index, points, plane, samples[1], c)
            cluster_of_sample[found.index] = found.numbers
        t_cluster = time.perf_counter()
        assignment = self.ids.update(cluster_of_sample, found.centroids)
        lut = np.array([0, *assignment.ids], dtype=np.uint16)
        coarse = lut[cluster_of_sample].reshape(samples)
        labels = coarse if c == 1 else cv2.resize(coarse, (w, h), interpolation=cv2.INTER_NEAREST)
        labels = np.where(above_table, labels, np.uint16(0)).astype(np.uint16)
        objects = self._describe(labels, assignment, found)
        t_end = time.perf_counter()
        timings = {"plane": (t_plane - t0) * 1e3, "cluster": (t_cluster - t_plane) * 1e3,
                   "ids": (t_end - t_cluster) * 1e3, "total": (t_end - t0) * 1e3}
        return SegmentationResult(labels, objects, plane, assignment.entered, assignment.left, timings)

    def _clusters(self, index: npt.NDArray[np.int64], points: FloatArray, plane: SupportPlane, width: int,
                  stride: int) -> _Clusters:
        """Cluster the object samples (flat ``index`` into a grid ``width`` wide, at ``stride`` px)."""
        cfg = self.config.cluster
        if len(index) == 0:
            return _Clusters.empty()
        component = voxel_components(points, cfg.voxel_m)
        order = np.argsort(component, kind="stable")  # index is ascending, so each run starts at its first sample
        component, index, points = component[order], index[order], points[order]
        starts = np.flatnonzero(np.r_[True, component[1:] != component[:-1]])
        counts = np.diff(np.r_[starts, len(component)])
        table_axes = np.vstack([plane_basis(plane.normal), plane.normal])
        local = project(points, table_axes)
        high, low = np.maximum.reduceat(local, starts, axis=0), np.minimum.reduceat(local, starts, axis=0)
        extent = high - low
        good = (counts * stride * stride >= cfg.min_pixels) & (extent.max(axis=1) <= cfg.max_extent_m)
        rank = np.argsort(index[starts[good]])  # raster order of the kept clusters' first samples
        number_of_component = np.zeros(len(starts), dtype=np.int64)
        number_of_component[np.flatnonzero(good)[rank]] = np.arange(1, len(rank) + 1)
        numbers = number_of_component[np.repeat(np.arange(len(starts)), counts)]
        kept = numbers > 0
        row, col = np.divmod(index, width)
        box_lo = np.stack([np.minimum.reduceat(col, starts), np.minimum.reduceat(row, starts)], axis=1)
        box_hi = np.stack([np.maximum.reduceat(col, starts), np.maximum.reduceat(row, starts)], axis=1)
        pick = np.flatnonzero(good)[rank]
        centroids = np.add.reduceat(points, starts, axis=0)[pick] / counts[pick, None]
        heights = np.maximum.reduceat(plane.height(points), starts)[pick]
        return _Clusters(index[kept], numbers[kept], centroids, extent[pick], heights,
                         box_lo[pick] * stride, (box_hi[pick] + 1) * stride)

    @staticmethod
    def _describe(labels: npt.NDArray[np.uint16], assignment: Assignment, found: _Clusters,
                  ) -> tuple[SegmentedObject, ...]:
        pixel_counts = np.bincount(labels.reshape(-1), minlength=max(assignment.ids, default=0) + 1)
        h, w = labels.shape
        objects = []
        for k, object_id in enumerate(assignment.ids):
            if object_id == 0:
                continue
            x0, y0 = (int(v) for v in found.box_lo[k])
            x1, y1 = min(int(found.box_hi[k][0]), w), min(int(found.box_hi[k][1]), h)
            objects.append(SegmentedObject(object_id, found.centroids[k], found.extents[k], float(found.heights[k]),
                                           int(pixel_counts[object_id]), (x0, y0, x1 - x0, y1 - y0),
                                           assignment.ages[k]))
        return tuple(sorted(objects, key=lambda o: o.object_id))


@dataclass(frozen=True)
class _Clusters:
    """The kept clusters of one frame (K of them) and their samples."""

    index: npt.NDArray[np.int64]
    """Flat sample indices of the clustered samples."""
    numbers: npt.NDArray[np.int64]
    """Cluster number (1..K) of each of them."""
    centroids: FloatArray
    """(K, 3) camera frame."""
    extents: FloatArray
    """(K, 3) along the table axes."""
    heights: FloatArray
    """(K,) highest point above the table."""
    box_lo: npt.NDArray[np.int64]
    """(K, 2) first pixel column and row."""
    box_hi: npt.NDArray[np.int64]
    """(K, 2) one past the last pixel column and row."""

    @staticmethod
    def empty() -> _Clusters:
        """No cluster."""
        none = np.zeros(0, dtype=np.int64)
        return _Clusters(none, none, np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros((0, 2), np.int64),
                         np.zeros((0, 2), np.int64))
