"""Robust masked depth: which pixels of an instance mask are really the object's surface.

A segmenter's mask also covers what it cannot tell apart: an occluder in front of the object, the
table behind its silhouette, mixed pixels along the edge. Fused or registered as object surface,
they bend the model and the pose. Every stage takes its mask through :func:`robust_mask` first
(prior, tracking and the keyframes tracking proposes, hence mapping), so both wirings see the same:
1. drop flying pixels: depth jumps to a 4-neighbour larger than ``jump_m + jump_fraction * z``;
2. erode the mask's edge by ``erode_px`` (kept when that leaves too little of a thin object);
3. keep the largest connected piece and the pieces whose depth range meets the kept ones' within a
   gap scaled by the object's width (occluders and background are other pieces, cut off by step 1 at
   their discontinuity; a self-occluded part of the object, such as a drill's handle behind its body,
   is a piece too, but its depths continue the object's);
4. keep a depth band around the kept pieces' median depth, as deep as the object is wide.
The object's width is the diagonal of the mask's bounding box at its median depth: an object's depth
extent is about its width (the area's square root was half of it on elongated objects, and the band and
the piece rule built on it cut away up to half of a clean drill mask).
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
    piece_gap_scale: float = 0.3
    """A piece whose depth range is farther than this x the object's width from the kept pieces' range is
    another object (clean synthetic masks: self-occluded parts 2-5 cm off at widths 0.17-0.24 m)."""
    piece_gap_min_m: float = 0.02
    band_scale: float = 1.0
    """Depth band half-width = this x the object's width (from the mask), at least ``band_min_m``."""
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


def _width_m(mask: npt.NDArray[np.bool_], z: float, fx: float) -> float:
    """The diagonal of the mask's bounding box at depth ``z``, in metres."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    return float(np.hypot(rows[-1] - rows[0] + 1, cols[-1] - cols[0] + 1)) * z / max(fx, 1e-6)


def _pieces_of_the_object(d: Float32Array, labels: npt.NDArray[np.integer], sizes: npt.NDArray[np.integer],
                          fx: float, cfg: MaskCleaningConfig) -> npt.NDArray[np.bool_]:
    """Step 3: the largest piece, then, largest first, each piece whose depth range meets the kept range."""
    order = np.argsort(-sizes)
    biggest = 1 + int(order[0])
    kept: npt.NDArray[np.bool_] = labels == biggest
    lo, hi = (float(v) for v in np.percentile(d[kept], [1, 99]))
    gap = max(cfg.piece_gap_min_m, cfg.piece_gap_scale * _width_m(labels > 0, float(np.median(d[kept])), fx))
    for k in 1 + order[1:]:
        if sizes[k - 1] < cfg.min_piece_share * sizes[biggest - 1]:
            break
        piece = labels == k
        a, b = (float(v) for v in np.percentile(d[piece], [1, 99]))
        if a - hi <= gap and lo - b <= gap:  # the ranges meet within the gap
            kept |= piece
            lo, hi = min(lo, a), max(hi, b)
    return kept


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
        keep = _pieces_of_the_object(d, np.asarray(labels), np.asarray(stats[1:, cv2.CC_STAT_AREA], np.int64), fx, cfg)
        z0 = float(np.median(d[keep]))
        band = max(cfg.band_min_m, cfg.band_scale * _width_m(keep, z0, fx))  # 4
        keep &= np.abs(d - z0) <= band
    kept = int(keep.sum())
    if kept < cfg.min_kept_share * valid:
        return CleanMask(m, valid, valid)
    out = np.zeros_like(m)
    out[y0:y1, x0:x1] = keep
    return CleanMask(out, valid, kept)
