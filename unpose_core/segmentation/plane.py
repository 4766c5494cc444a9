"""Support plane by RANSAC on a subsampled cloud, and the table's outline on that plane."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from unpose_core.segmentation.records import SupportPlane

if TYPE_CHECKING:
    import numpy.typing as npt

    from unpose_core.interfaces import FloatArray
    from unpose_core.segmentation.config import PlaneConfig

_MIN_SAMPLES = 50
"""Fewer valid depth samples than this: no plane is attempted."""
_REFINE_STEPS = 2
"""Least-squares refits on the inliers after RANSAC."""


def _orient(normal: FloatArray, offset: float) -> tuple[FloatArray, float]:
    """Flip the plane so that the camera centre lies on its positive side."""
    return (-normal, -offset) if offset < 0 else (normal, offset)


def project(points: FloatArray, axes: FloatArray) -> FloatArray:
    """(N, 3) points times the (A, 3) axes, (N, A), spelled out per axis.

    A matrix product would go to BLAS, whose worker threads spin-wait: on two shared cores that made
    a frame 5x slower (measured 150 ms against 28 ms with one BLAS thread).
    """
    axes = np.atleast_2d(axes)
    out: FloatArray = np.stack([points[:, 0] * a[0] + points[:, 1] * a[1] + points[:, 2] * a[2] for a in axes],
                               axis=1)
    return out


def _refit(points: FloatArray) -> tuple[FloatArray, float]:
    """Least-squares plane of (N, 3) points: the smallest principal axis through their mean."""
    centre = points.mean(axis=0)
    centred = points - centre
    scatter = np.einsum("ni,nj->ij", centred, centred)  # einsum without optimize: no BLAS threads
    _, vectors = np.linalg.eigh(scatter)
    normal = vectors[:, 0] / np.linalg.norm(vectors[:, 0])
    return _orient(normal, float(-normal @ centre))


def ransac_plane(points: FloatArray, config: PlaneConfig, rng: np.random.Generator,
                 previous: SupportPlane | None = None, *, parallel_to: FloatArray | None = None,
                 min_inliers: int | None = None) -> SupportPlane | None:
    """The plane with most inliers among ``config.iterations`` random triples (and ``previous``).

    ``points`` are the (N, 3) valid samples of one frame. With ``parallel_to`` only hypotheses
    within ``config.parallel_deg`` of that normal count. Returns None when fewer than ``min_inliers``
    (default: ``config.min_inlier_fraction`` of the samples) lie on the best plane; its
    ``inlier_fraction`` is relative to ``len(points)``.
    """
    n = len(points)
    needed = config.min_inlier_fraction * n if min_inliers is None else min_inliers
    if n < _MIN_SAMPLES:
        return None
    scored = points if n <= config.max_points else points[rng.integers(0, n, config.max_points)]
    triples = scored[rng.integers(0, len(scored), size=(config.iterations, 3))]  # (H, 3, 3)
    normals = np.cross(triples[:, 1] - triples[:, 0], triples[:, 2] - triples[:, 0])
    norms = np.linalg.norm(normals, axis=1)
    keep = norms > 1e-9
    normals = normals[keep] / norms[keep, None]
    offsets = -np.einsum("hk,hk->h", normals, triples[keep, 0])
    if previous is not None:
        normals = np.vstack([normals, previous.normal[None]])
        offsets = np.append(offsets, previous.offset)
    if parallel_to is not None:
        parallel = np.abs(normals @ parallel_to) >= np.cos(np.deg2rad(config.parallel_deg))
        normals, offsets = normals[parallel], offsets[parallel]
    if len(normals) == 0:
        return None
    sc, nm = scored.astype(np.float32), normals.astype(np.float32)
    distance = sc[:, 0:1] * nm[:, 0] + sc[:, 1:2] * nm[:, 1] + sc[:, 2:3] * nm[:, 2] + offsets.astype(np.float32)
    counts = (np.abs(distance) < config.distance_m).sum(axis=0)
    best = int(np.argmax(counts))
    return _refined(points, normals[best], float(offsets[best]), config, needed)


def _refined(points: FloatArray, normal: FloatArray, offset: float, config: PlaneConfig,
             needed: float) -> SupportPlane | None:
    """Least-squares refits on the plane's inliers; None when fewer than ``needed`` remain."""
    inliers = np.abs(project(points, normal)[:, 0] + offset) < config.distance_m
    for _ in range(_REFINE_STEPS):
        if inliers.sum() < 3:
            return None
        normal, offset = _refit(points[inliers])
        inliers = np.abs(project(points, normal)[:, 0] + offset) < config.distance_m
    if inliers.sum() < needed:
        return None
    fraction = float(inliers.mean())
    normal, offset = _orient(normal, offset)
    return SupportPlane(normal, offset, fraction)


def follow_plane(points: FloatArray, previous: SupportPlane, config: PlaneConfig) -> SupportPlane | None:
    """The previous frame's plane refitted to this frame's samples, while it still holds its support.

    It must keep ``config.keep_previous_fraction`` of the inlier share it had (and the minimum of a
    new plane); otherwise None and the caller searches again (the camera moved far, the table left).
    """
    if len(points) < _MIN_SAMPLES or config.keep_previous_fraction <= 0:
        return None
    needed = max(config.min_inlier_fraction, config.keep_previous_fraction * previous.inlier_fraction) * len(points)
    return _refined(points, previous.normal, previous.offset, config, needed)


def plane_basis(normal: FloatArray) -> FloatArray:
    """(2, 3): two unit axes spanning the plane, orthogonal to ``normal`` and to each other."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(normal, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    return np.stack([e1, e2])


@dataclass(frozen=True)
class TableOutline:
    """The table's convex outline rasterized on the plane (cells of ``cell_m``), for inside tests."""

    basis: FloatArray
    """(2, 3) in-plane axes (:func:`plane_basis`)."""
    origin: FloatArray
    """(2,) plane coordinates of cell (0, 0)'s corner."""
    cell_m: float
    inside: npt.NDArray[np.bool_]
    """(rows, cols) True inside the grown outline; rows follow the second axis."""

    def contains(self, points: FloatArray) -> npt.NDArray[np.bool_]:
        """Whether the feet of (N, 3) points on the plane lie inside the outline."""
        uv = np.floor((project(points, self.basis) - self.origin) / self.cell_m).astype(np.int64)
        rows, cols = self.inside.shape
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < cols) & (uv[:, 1] >= 0) & (uv[:, 1] < rows)
        out = np.zeros(len(points), dtype=bool)
        out[ok] = self.inside[uv[ok, 1], uv[ok, 0]]
        return out


def table_outline(grid_points: FloatArray, grid_valid: npt.NDArray[np.bool_], plane: SupportPlane,
                  distance_m: float, margin_m: float, cell_m: float = 0.01) -> TableOutline | None:
    """Convex hull of the largest 8-connected region of plane inliers in a (h, w) sample grid.

    ``grid_points`` is (h, w, 3) camera-frame points of the subsampled depth image, ``grid_valid``
    marks the samples with depth. The hull is grown by ``margin_m``. None when no inlier exists.
    """
    on_plane = grid_valid & (np.abs(plane.height(grid_points.reshape(-1, 3))).reshape(grid_valid.shape)
                             < distance_m)
    count, regions, stats, _ = cv2.connectedComponentsWithStats(on_plane.astype(np.uint8), connectivity=8)
    if count < 2:
        return None
    largest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    basis = plane_basis(plane.normal)
    uv = project(grid_points[regions == largest], basis)  # (M, 2)
    hull = cv2.convexHull(uv.astype(np.float32)).reshape(-1, 2).astype(np.float64)
    origin = hull.min(axis=0) - margin_m - cell_m
    size = np.ceil((hull.max(axis=0) + margin_m + cell_m - origin) / cell_m).astype(int) + 1
    inside = np.zeros((size[1], size[0]), dtype=np.uint8)
    cv2.fillConvexPoly(inside, np.rint((hull - origin) / cell_m).astype(np.int32), 1)
    grow = max(1, round(margin_m / cell_m))
    inside = cv2.dilate(inside, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * grow + 1, 2 * grow + 1)))
    return TableOutline(basis, origin, cell_m, inside.astype(bool))
