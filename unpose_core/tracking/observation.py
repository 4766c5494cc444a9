"""One frame's view of one object, cut down to what registration and scoring compare against.

The comparison grid is a square crop around the mask, resampled to ``grid`` x ``grid`` cells: cheap
enough to score hundreds of pose hypotheses at once, and the same size whatever the object's
distance, so scores compare between frames.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from unpose_core.geometry.pointcloud import pixels_to_points
from unpose_core.tracking.errors import TrackingError

if TYPE_CHECKING:
    from unpose_core.interfaces import CameraIntrinsics, Float32Array, FloatArray, RgbdFrame, UInt8Array

BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True)
class GridView:
    """The observation resampled on a square grid over the object's crop."""

    x0: float
    """Left edge of the crop, pixels."""
    y0: float
    """Top edge of the crop, pixels."""
    cell_px: float
    """Side of one cell, pixels."""
    size: int
    """Cells per side."""
    depth: Float32Array
    """(G, G) scene depth at the cell centres (every pixel, not only the object's), 0 = none."""
    mask: BoolArray
    """(G, G) object mask at the cell centres (with valid depth)."""
    color: Float32Array
    """(G, G, 3) RGB in [0, 1] at the cell centres."""


@dataclass(frozen=True)
class ObjectObservation:
    """An object in one RGB-D frame: its masked cloud and its comparison grids."""

    intrinsics: CameraIntrinsics
    points: FloatArray
    """(N, 3) masked cloud in the camera frame (subsampled to a budget), metres."""
    colors: UInt8Array
    """(N, 3) its RGB."""
    num_pixels: int
    """Masked pixels with valid depth (before subsampling)."""
    bbox: tuple[int, int, int, int]
    """``(x0, y0, width, height)`` of the mask's valid pixels."""
    coarse: GridView
    fine: GridView

    @property
    def centroid(self) -> FloatArray:
        """Mean of the masked cloud."""
        mean: FloatArray = self.points.mean(axis=0)
        return mean

    @property
    def median_depth(self) -> float:
        """Median depth of the masked cloud, metres."""
        return float(np.median(self.points[:, 2]))


def clean_depth(depth: npt.NDArray[np.floating]) -> Float32Array:
    """Depth with NaN, inf and negative values set to 0 (no measurement)."""
    d = np.asarray(depth, dtype=np.float32)
    return np.where(np.isfinite(d) & (d > 0), d, np.float32(0.0)).astype(np.float32)


def _grid(color: UInt8Array, depth: Float32Array, mask: BoolArray, bbox: tuple[int, int, int, int],
          size: int, pad: float) -> GridView:
    x0, y0, w, h = bbox
    side = max(w, h) * (1.0 + 2.0 * pad)
    gx0 = x0 + w / 2.0 - side / 2.0
    gy0 = y0 + h / 2.0 - side / 2.0
    cell = side / size
    centres = (np.arange(size) + 0.5) * cell
    u = np.floor(gx0 + centres).astype(int)
    v = np.floor(gy0 + centres).astype(int)
    H, W = depth.shape
    inside_u, inside_v = (u >= 0) & (u < W), (v >= 0) & (v < H)
    uu, vv = np.clip(u, 0, W - 1), np.clip(v, 0, H - 1)
    inside = inside_v[:, None] & inside_u[None, :]
    d = np.where(inside, clean_depth(depth[vv[:, None], uu[None, :]]), 0.0).astype(np.float32)
    m = inside & mask[vv[:, None], uu[None, :]] & (d > 0)
    c = np.where(inside[..., None], color[vv[:, None], uu[None, :]], 0).astype(np.float32) / 255.0
    return GridView(gx0, gy0, cell, size, d, m, c)


def observe(frame: RgbdFrame, mask: npt.NDArray[np.generic], *, min_pixels: int = 50, max_points: int = 3000,
            coarse_grid: int = 24, fine_grid: int = 40, pad: float = 0.15, seed: int = 0) -> ObjectObservation:
    """Cut one object out of a frame; raises :class:`TrackingError` when too little of it is usable."""
    m = np.asarray(mask).astype(bool)
    raw = np.asarray(frame.depth)
    if m.shape != raw.shape or frame.color.shape[:2] != raw.shape:
        msg = f"mask {m.shape}, colour {frame.color.shape[:2]} and depth {raw.shape} sizes disagree"
        raise TrackingError(msg)
    # Work inside the mask's box: cleaning and scanning the whole frame cost more than the rest.
    rows, cs = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
    y0, x0 = (int(rows[0]), int(cs[0])) if len(rows) else (0, 0)
    y1, x1 = (int(rows[-1]) + 1, int(cs[-1]) + 1) if len(rows) else (0, 0)
    depth = clean_depth(raw[y0:y1, x0:x1])
    valid = m[y0:y1, x0:x1] & (depth > 0)
    v, u = np.nonzero(valid)
    n = len(v)
    if n < min_pixels:
        msg = f"only {n} masked pixels with valid depth (< {min_pixels})"
        raise TrackingError(msg)
    bbox = (x0 + int(u.min()), y0 + int(v.min()), int(u.max() - u.min() + 1), int(v.max() - v.min() + 1))
    if n > max_points:  # sample pixels first: back-projecting all of them cost more than the rest
        sel = np.random.default_rng(seed).choice(n, max_points, replace=False)
        v, u = v[sel], u[sel]
    pts = pixels_to_points(x0 + u, y0 + v, depth[v, u], frame.intrinsics)
    cols = frame.color[y0 + v, x0 + u]
    return ObjectObservation(frame.intrinsics, pts, cols, n, bbox,
                             _grid(frame.color, raw, m, bbox, coarse_grid, pad),
                             _grid(frame.color, raw, m, bbox, fine_grid, pad))
