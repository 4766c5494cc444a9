"""Robust masked depth: which pixels of an instance mask are really the object's surface.

A segmenter's mask also covers what it cannot tell apart: an occluder in front of the object, the
table behind its silhouette, mixed pixels along the edge. Fused or registered as object surface,
they bend the model and the pose. Every stage takes its mask through :func:`robust_mask` first
(prior, tracking and the keyframes tracking proposes, hence mapping), so both wirings see the same:
1. drop flying pixels: depth jumps to a 4-neighbour larger than ``jump_m + jump_fraction * z``;
2. erode the mask's edge by ``erode_px`` (kept when that leaves too little of a thin object);
3. keep the largest connected piece and the pieces near it in depth (occluders are other pieces:
   step 1 cut them off at the depth discontinuity);
4. keep a depth band around the piece's median depth, as deep as the object is wide.
The share rejected is reported, so a node can count it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

if TYPE_CHECKING:
    import numpy.typing as npt

    from unpose_core.interfaces import Float32Array


@dataclass(frozen=True)
class MaskCleaningConfig:
    """How strictly masked depth is cleaned."""

    enabled: bool = True
    """False = masks are used as given (the dataset's ground-truth masks need nothing)."""
    erode_px: int = 0
    """Pixels removed along the mask's edge (mixed pixels; step 1 already drops those at a depth jump, and
    on LM-O's real Kinect frame one eroded pixel took 20 % of the glue's thin mask)."""
    jump_m: float = 0.01
    """A depth step to a neighbour larger than this plus ``jump_fraction`` of the depth is a discontinuity."""
    jump_fraction: float = 0.02
    min_piece_share: float = 0.1
    """Pieces smaller than this share of the largest are dropped."""
    piece_depth_m: float = 0.05
    """Pieces whose median depth is this much farther from the largest piece's are other objects."""
    band_scale: float = 1.0
    """Depth band half-width = this x the object's lateral size (from the mask), at least ``band_min_m``."""
    band_min_m: float = 0.03
    min_kept_share: float = 0.3
    """When cleaning would keep less than this share of the valid pixels, the mask is kept as given."""


@dataclass(frozen=True)
class CleanMask:
    """The cleaned mask and what was removed."""

    mask: npt.NDArray[np.bool_]
    """(H, W) pixels kept: object surface with valid depth."""
    valid_pixels: int
    """Masked pixels with depth before cleaning."""
    kept_pixels: int

    @property
    def rejected_share(self) -> float:
        """Share of the valid masked pixels removed."""
        return 1.0 - self.kept_pixels / self.valid_pixels if self.valid_pixels else 0.0


def _discontinuities(depth: Float32Array, cfg: MaskCleaningConfig) -> npt.NDArray[np.bool_]:
    """Pixels with a depth jump to a 4-neighbour (either side of it)."""
    limit = cfg.jump_m + cfg.jump_fraction * depth
    has = depth > 0
    out = np.zeros(depth.shape, bool)
    down = has[:-1] & has[1:] & (np.abs(depth[1:] - depth[:-1]) > limit[:-1])
    out[:-1] |= down
    out[1:] |= down
    right = has[:, :-1] & has[:, 1:] & (np.abs(depth[:, 1:] - depth[:, :-1]) > limit[:, :-1])
    out[:, :-1] |= right
    out[:, 1:] |= right
    return out


def robust_mask(depth: Float32Array, mask: npt.NDArray[np.generic], fx: float,
                cfg: MaskCleaningConfig | None = None) -> CleanMask:
    """Steps 1-4 of the module docstring on the mask's bounding box; ``fx`` in pixels (the band's scale).

    ``depth`` in metres may hold NaN, inf or <= 0 for "no measurement" (those pixels are never kept).
    """
    cfg = cfg or MaskCleaningConfig()
    m = np.asarray(mask).astype(bool) & (depth > 0) & (depth < np.inf)
    valid = int(m.sum())
    if not cfg.enabled or valid == 0:
        return CleanMask(m, valid, valid)
    rows, cols = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
    y0, y1 = max(int(rows[0]) - 1, 0), min(int(rows[-1]) + 2, m.shape[0])
    x0, x1 = max(int(cols[0]) - 1, 0), min(int(cols[-1]) + 2, m.shape[1])
    d = np.where(m[y0:y1, x0:x1], depth[y0:y1, x0:x1], 0.0).astype(np.float32)
    keep = d > 0
    keep &= ~_discontinuities(d, cfg)  # 1
    if cfg.erode_px > 0:  # 2
        kernel = np.ones((2 * cfg.erode_px + 1, 2 * cfg.erode_px + 1), np.uint8)
        eroded = cv2.erode(keep.astype(np.uint8), kernel).astype(bool)
        if eroded.sum() >= cfg.min_kept_share * keep.sum():
            keep = eroded
    n, labels, stats, _ = cv2.connectedComponentsWithStats(keep.astype(np.uint8), connectivity=8)  # 3
    if n > 1:
        sizes = stats[1:, cv2.CC_STAT_AREA]
        biggest = 1 + int(np.argmax(sizes))
        z0 = float(np.median(d[labels == biggest]))
        kept_label = np.zeros(n, bool)
        for k in range(1, n):
            kept_label[k] = k == biggest or (sizes[k - 1] >= cfg.min_piece_share * sizes[biggest - 1]
                                             and abs(float(np.median(d[labels == k])) - z0) <= cfg.piece_depth_m)
        keep = kept_label[labels]
        size_m = np.sqrt(float(keep.sum())) * z0 / max(fx, 1e-6)  # 4
        band = max(cfg.band_min_m, cfg.band_scale * size_m)
        keep &= np.abs(d - z0) <= band
    kept = int(keep.sum())
    if kept < cfg.min_kept_share * valid:
        return CleanMask(m, valid, valid)
    out = np.zeros_like(m)
    out[y0:y1, x0:x1] = keep
    return CleanMask(out, valid, kept)
