"""Image crops (regions of interest) as pinhole cameras of their own.

A crop of a pinhole image is itself a pinhole image: pixel ``(i, j)`` of the crop that starts at
``(x0, y0)`` is pixel ``(x0 + i, y0 + j)`` of the full image, so the crop's principal point is
``(cx - x0, cy - y0)`` and focal lengths are unchanged. Renderers therefore never see ROIs.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from unpose_core.gaussians.errors import RenderError

if TYPE_CHECKING:
    import numpy.typing as npt

    from unpose_core.interfaces import CameraIntrinsics


@dataclass(frozen=True)
class Roi:
    """An axis-aligned sub-rectangle of an image, in pixels (half-open: ``x0 <= x < x0 + width``)."""

    x0: int
    """First column."""
    y0: int
    """First row."""
    width: int
    """Number of columns."""
    height: int
    """Number of rows."""

    @property
    def slices(self) -> tuple[slice, slice]:
        """``(rows, cols)`` slices that cut this region out of an ``(H, W, ...)`` array."""
        return slice(self.y0, self.y0 + self.height), slice(self.x0, self.x0 + self.width)

    def clipped(self, width: int, height: int) -> Roi:
        """Intersect with a ``width`` x ``height`` image."""
        x0, y0 = max(self.x0, 0), max(self.y0, 0)
        x1, y1 = min(self.x0 + self.width, width), min(self.y0 + self.height, height)
        return Roi(x0, y0, max(x1 - x0, 0), max(y1 - y0, 0))


def crop_intrinsics(intrinsics: CameraIntrinsics, roi: Roi) -> CameraIntrinsics:
    """Return the pinhole camera of the crop ``roi`` of an image taken with ``intrinsics``."""
    if roi.width <= 0 or roi.height <= 0:
        msg = f"empty crop {roi}"
        raise RenderError(msg)
    return replace(intrinsics, width=roi.width, height=roi.height,
                   cx=intrinsics.cx - roi.x0, cy=intrinsics.cy - roi.y0)


def mask_roi(mask: npt.NDArray[np.bool_], pad: int, multiple: int = 1) -> Roi | None:
    """Bounding box of a boolean mask grown by ``pad`` pixels, clipped to the image; None if empty.

    ``multiple`` rounds width and height up (before clipping) so that crops of similar size share
    shapes, which keeps allocator reuse high during tracking.
    """
    rows, cols = np.any(mask, axis=1), np.any(mask, axis=0)
    if not rows.any():
        return None
    y0, y1 = np.flatnonzero(rows)[[0, -1]]
    x0, x1 = np.flatnonzero(cols)[[0, -1]]
    x0, y0 = int(x0) - pad, int(y0) - pad
    w, h = int(x1) + pad + 1 - x0, int(y1) + pad + 1 - y0
    w, h = -(-w // multiple) * multiple, -(-h // multiple) * multiple
    return Roi(x0, y0, w, h).clipped(mask.shape[1], mask.shape[0])


def scale_intrinsics(intrinsics: CameraIntrinsics, factor: float) -> CameraIntrinsics:
    """Intrinsics of the image resized by ``factor`` (pixel centres at integers, OpenCV convention)."""
    return replace(intrinsics, width=round(intrinsics.width * factor), height=round(intrinsics.height * factor),
                   fx=intrinsics.fx * factor, fy=intrinsics.fy * factor,
                   cx=(intrinsics.cx + 0.5) * factor - 0.5, cy=(intrinsics.cy + 0.5) * factor - 0.5)
