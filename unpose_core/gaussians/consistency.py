"""Multi-view consistency: where real keyframes overrule the prior's geometry, and floaters they expose.

A real view measures the surface it sees; the space in front of that surface is free and the space
just behind it is the object's inside. Three rules follow, all judged per Gaussian centre or pixel
against the real keyframes' depth inside their masks:

- **Seen through** (:func:`seen_through`): a centre in front of a real view's measured depth is in free
  space (the free-space carving the mapping stage has always done).
- **Hidden inside** (:func:`hidden_inside`): a centre that at least ``min_real_views`` real views see
  in their mask, that lies behind the measured surface in every one of them, and whose distance to
  the measured points is between ``tolerance_m`` and ``behind_band_m``, with measured surface beyond
  it too (enclosed), is a floater inside the object: no view confirms it and no view can, yet it
  counts in the model's points (a grasp planner's collision model, the benchmark's Chamfer). On
  LM-O scene 2 with 16 real views, the prior's Gaussians left in the field sat a median 10 mm inside
  the true surface, and were 47 % of the ape's model.
- **Superseded prior pixels** (:func:`superseded_pixels`): a pixel of a virtual (prior) view whose
  surface point some real view measured (the point lies in front of, or within
  ``supersede_band_m`` behind, the real depth) no longer constrains the field: otherwise the prior's
  guess of a surface the camera has measured pulls the measured Gaussians towards it (2.8 mm inwards,
  median, on the same run). The prior keeps its weight where no real view has looked.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from unpose_core.geometry.pointcloud import backproject_pixels, pixels_in_view, pixels_to_points, transform

if TYPE_CHECKING:
    from collections.abc import Sequence

    import numpy.typing as npt

    from unpose_core.gaussians.keyframe import Keyframe
    from unpose_core.gaussians.mapping import Mapper
    from unpose_core.interfaces import FloatArray


@dataclass(frozen=True)
class ConsistencyRule:
    """Thresholds of the hidden-inside and superseded-prior rules."""

    min_real_views: int = 3
    """A centre is judged hidden only where at least this many real views see its position in their mask."""
    tolerance_m: float = 0.005
    """Within this of a real view's measured depth, a centre is confirmed by that view."""
    behind_band_m: float = 0.02
    """Hidden centres at most this far from the measured points are removed: farther ones may be the
    object's unseen far side (its bottom on a table)."""
    enclosure_reach_m: float = 0.15
    """A hidden centre must also have measured surface beyond it, looking this far (about an object's size)."""
    enclosure_radius_m: float = 0.005
    """...within this distance of that ray."""
    supersede_band_m: float = 0.02
    """A prior pixel is superseded where a real view measured a surface at most this far in front of its point."""
    supersede: bool = True
    """Apply the superseded-prior rule (off: the prior's views weigh everywhere, as before)."""
    remove_hidden: bool = True
    """Apply the hidden-inside rule."""


def depth_offsets(points: FloatArray, keyframe: Keyframe) -> tuple[npt.NDArray[np.bool_], FloatArray]:
    """Per point: whether the keyframe measured depth inside its mask at the point's pixel, and z - depth there."""
    u, v, z, inside = pixels_in_view(points, keyframe.T_object_camera, keyframe.intrinsics)
    measured = np.zeros(len(z))
    in_mask = np.zeros(len(z), dtype=bool)
    measured[inside] = keyframe.depth[v[inside], u[inside]]
    in_mask[inside] = keyframe.mask[v[inside], u[inside]]
    valid = inside & in_mask & (measured > 0)
    return valid, np.where(valid, z - measured, 0.0)


def seen_through(points: FloatArray, radii: FloatArray, keyframe: Keyframe, tolerance_m: float,
                 radius_sigmas: float = 3.0, window_px: int = 2) -> npt.NDArray[np.bool_]:
    """(N,) centres in front of a real keyframe's measured depth (anywhere in its image, not only the mask).

    The depth compared is the nearest measured within ``window_px`` of the centre's pixel: a centre on
    a thin rim or an edge projects, by rounding, onto pixels that see the surface behind it, and with
    the pixel's own depth every view eroded the silhouette edges it saw (held-out PSNR of the synthetic
    mug 30.3 -> 25.6 dB over 16 views).
    """
    u, v, z, inside = pixels_in_view(points, keyframe.T_object_camera, keyframe.intrinsics)
    depth = keyframe.depth.astype(np.float32)
    if window_px > 0:
        nearest = ndimage.minimum_filter(np.where(depth > 0, depth, np.inf), size=2 * window_px + 1, mode="nearest")
        depth = np.where(np.isfinite(nearest), nearest, 0.0).astype(np.float32)
    d = np.zeros(len(z))
    d[inside] = depth[v[inside], u[inside]]
    return inside & (d > 0) & (z < d - np.maximum(tolerance_m, radius_sigmas * radii))


def hidden_inside(points: FloatArray, real_keyframes: Sequence[Keyframe], rule: ConsistencyRule,
                  ) -> npt.NDArray[np.bool_]:
    """(N,) centres behind the measured surface in every real view that sees them, near but not on it.

    Near: within ``behind_band_m`` of a measured point (any real view's), in 3D; along one view's ray a
    point just inside the surface can lie far behind it when the view is oblique.
    """
    seen = np.zeros(len(points), dtype=np.int64)
    behind = np.zeros(len(points), dtype=np.int64)
    for kf in real_keyframes:
        valid, dz = depth_offsets(points, kf)
        seen += valid
        behind += valid & (dz > rule.tolerance_m)
    candidates: npt.NDArray[np.bool_] = (seen >= max(rule.min_real_views, 1)) & (behind == seen)
    if not candidates.any():
        return candidates
    measured = measured_points(real_keyframes)
    tree = cKDTree(measured)
    idx = np.flatnonzero(candidates)
    distance, nearest = tree.query(points[idx], distance_upper_bound=rule.behind_band_m)
    near = (distance > rule.tolerance_m) & (distance < rule.behind_band_m)
    idx, nearest = idx[near], nearest[near]
    out = np.zeros(len(points), dtype=bool)
    out[idx[_enclosed(points[idx], measured[nearest], tree, rule)]] = True
    return out


def _enclosed(points: FloatArray, nearest_measured: FloatArray, tree: cKDTree, rule: ConsistencyRule,
              ) -> npt.NDArray[np.bool_]:
    """(M,) whether measured surface lies on the far side too.

    That is, the ray from the nearest measured point through the centre, continued, passes within
    ``enclosure_radius_m`` of a measured point.
    A floater inside a well-observed object is enclosed; the unseen back of a thin object (a glue
    stick seen from one side) is not, though it lies as close behind the measured front.
    """
    if not len(points):
        return np.zeros(0, dtype=bool)
    inward = points - nearest_measured
    inward /= np.linalg.norm(inward, axis=1, keepdims=True)
    steps = np.arange(2.0 * rule.enclosure_radius_m, rule.enclosure_reach_m, rule.enclosure_radius_m)
    samples = points[:, None, :] + steps[None, :, None] * inward[:, None, :]  # (M, S, 3)
    d, _ = tree.query(samples.reshape(-1, 3), distance_upper_bound=rule.enclosure_radius_m)
    hit: npt.NDArray[np.bool_] = np.isfinite(d).reshape(len(points), len(steps)).any(axis=1)
    return hit


def measured_points(real_keyframes: Sequence[Keyframe], per_view: int = 20_000) -> FloatArray:
    """Object-frame points of the real keyframes' masked depth (a seeded subsample of each view)."""
    clouds = []
    for i, kf in enumerate(real_keyframes):
        rows, cols = np.nonzero(kf.mask.astype(bool) & (kf.depth > 0))
        if len(rows) > per_view:
            pick = np.random.default_rng(i).choice(len(rows), per_view, replace=False)
            rows, cols = rows[pick], cols[pick]
        clouds.append(transform(kf.T_object_camera, backproject_pixels(kf.depth, kf.intrinsics, rows, cols)))
    return np.concatenate(clouds) if clouds else np.zeros((1, 3)) + np.inf


def superseded_pixels(virtual: Keyframe, real_keyframes: Sequence[Keyframe], rule: ConsistencyRule,
                      ) -> npt.NDArray[np.bool_]:
    """(H, W) pixels of a virtual view whose surface point a real keyframe has measured."""
    h, w = virtual.depth.shape
    rows, cols = np.nonzero(virtual.mask.astype(bool) & (virtual.depth > 0))
    out = np.zeros((h, w), dtype=bool)
    if not len(rows) or not real_keyframes:
        return out
    z = virtual.depth[rows, cols].astype(np.float64)
    if virtual.orthographic:  # fx, fy are pixels per metre: the rays are parallel
        k = virtual.intrinsics
        points_c = np.stack([(cols - k.cx) / k.fx, (rows - k.cy) / k.fy, z], axis=1)
    else:
        points_c = pixels_to_points(cols, rows, z, virtual.intrinsics)
    points = transform(virtual.T_object_camera, points_c)
    hit = np.zeros(len(z), dtype=bool)
    for kf in real_keyframes:
        valid, dz = depth_offsets(points, kf)
        hit |= valid & (dz < rule.supersede_band_m)
    out[rows[hit], cols[hit]] = True
    return out


def supersede_prior(mapper: Mapper, rule: ConsistencyRule) -> int:
    """Weigh each virtual keyframe by its own certainty, zeroed where a real keyframe measured its surface.

    Returns how many pixels were zeroed (:func:`superseded_pixels`). Recomputed from the keyframe's own
    certainty on every call, so it follows refined real poses and new keyframes.
    """
    real = mapper.real_keyframes()
    total = 0
    for kf_id in mapper.virtual_keyframe_ids():
        kf = mapper.keyframe(kf_id)
        own = np.ones(kf.depth.shape, np.float32) if kf.certainty is None else kf.certainty.astype(np.float32)
        cut = superseded_pixels(kf, real, rule) if rule.supersede else np.zeros(own.shape, dtype=bool)
        total += int(cut.sum())
        mapper.set_weight(kf_id, np.where(cut, np.float32(0.0), own))
    return total


def consistency_pass(mapper: Mapper, rule: ConsistencyRule, carve_tolerance_m: float) -> int:
    """Hidden-inside removal, then free-space carving by every real keyframe; returns how many were removed."""
    removed = 0
    real = mapper.real_keyframes()
    if rule.remove_hidden and len(real) >= rule.min_real_views and mapper.field.num:
        means, _ = mapper.centres()
        removed += mapper.remove_gaussians(hidden_inside(means, real, rule))
    if carve_tolerance_m > 0:
        removed += sum(mapper.carve(kf_id, carve_tolerance_m) for kf_id in mapper.keyframe_ids)
    return removed
