"""The input image of Wonder3D: the masked object, recentred and rescaled on a white square.

As Wonder3D's ``SingleImageDataset.load_image``: crop the mask's bounding box, scale it so that its
longer side is ``crop_size`` pixels (bicubic), paste it in the centre of a ``resolution`` square and
composite on white with the (resized) mask as alpha.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from PIL import Image

from unpose_core.prior.wonder3d.errors import Wonder3DError

if TYPE_CHECKING:
    from unpose_core.interfaces import UInt8Array


@dataclass(frozen=True)
class CropTransform:
    """Maps pixel coordinates of the given crop to the Wonder3D input image (= view 0's image).

    ``prior = (crop - box_min) * scale + offset`` per axis, pixel centres at integer + 0.5.
    """

    box: tuple[int, int, int, int]
    """Object bounding box in the given crop (x0, y0, x1, y1), x1 / y1 exclusive."""
    scale: tuple[float, float]
    """(sx, sy) prior pixels per crop pixel."""
    offset: tuple[int, int]
    """(ox, oy) top-left of the pasted box in the prior image."""

    def to_prior(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) crop pixel coordinates (x, y) -> prior image coordinates."""
        uv = np.asarray(uv, dtype=np.float64)
        box_min = np.array(self.box[:2], dtype=np.float64)
        out: np.ndarray = (uv - box_min) * np.array(self.scale) + np.array(self.offset, dtype=np.float64)
        return out


def prepare_input(rgb: UInt8Array, mask: np.ndarray, resolution: int = 256,
                  crop_size: int | None = 192) -> tuple[UInt8Array, CropTransform]:
    """Build Wonder3D's conditioning image from an object crop.

    Args:
        rgb: (H, W, 3) uint8 RGB crop of the observation.
        mask: (H, W) bool object mask.
        resolution: Side of the output square.
        crop_size: Longer side of the object in the output; None = pad the whole crop to a square.

    Returns:
        ((resolution, resolution, 3) uint8 image on white, the crop-to-image transform).

    Raises:
        Wonder3DError: On shape mismatches or an empty mask.

    """
    rgb, mask = np.asarray(rgb), np.asarray(mask, dtype=bool)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8 or mask.shape != rgb.shape[:2]:
        msg = f"need an (H, W, 3) uint8 image and an (H, W) mask, got {rgb.shape} {rgb.dtype} and {mask.shape}"
        raise Wonder3DError(msg)
    ys, xs = np.nonzero(mask)
    if ys.size == 0:
        msg = "the object mask is empty"
        raise Wonder3DError(msg)
    if crop_size is None:
        side = max(rgb.shape[:2])
        x0, y0 = (rgb.shape[1] - side) // 2, (rgb.shape[0] - side) // 2
        box = (x0, y0, x0 + side, y0 + side)  # a square box around the whole crop
        target = resolution
    else:
        box = (int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1)
        target = crop_size
    # 1. Cut the box (padding with background where a square box leaves the crop).
    w, h = box[2] - box[0], box[3] - box[1]
    obj = np.full((h, w, 3), 255, dtype=np.uint8)
    alpha = np.zeros((h, w), dtype=np.uint8)
    sx0, sy0 = max(box[0], 0), max(box[1], 0)
    sx1, sy1 = min(box[2], rgb.shape[1]), min(box[3], rgb.shape[0])
    sub = mask[sy0:sy1, sx0:sx1]
    obj[sy0 - box[1]:sy1 - box[1], sx0 - box[0]:sx1 - box[0]][sub] = rgb[sy0:sy1, sx0:sx1][sub]
    alpha[sy0 - box[1]:sy1 - box[1], sx0 - box[0]:sx1 - box[0]] = sub * 255
    # 2. Scale the longer side to the target (Wonder3D: int(scale * side), PIL's bicubic).
    scale = target / max(h, w)
    nw, nh = max(int(scale * w), 1), max(int(scale * h), 1)
    obj_r = np.asarray(Image.fromarray(obj).resize((nw, nh), Image.Resampling.BICUBIC), dtype=np.float32)
    a_r = np.asarray(Image.fromarray(alpha).resize((nw, nh), Image.Resampling.BICUBIC), dtype=np.float32) / 255.0
    # 3. Paste in the centre of a white square, compositing with the resized mask as alpha.
    out = np.full((resolution, resolution, 3), 255.0, dtype=np.float32)
    ox, oy = (resolution - nw) // 2, (resolution - nh) // 2
    patch = obj_r * a_r[..., None] + 255.0 * (1.0 - a_r[..., None])
    ys0, xs0 = max(oy, 0), max(ox, 0)
    ys1, xs1 = min(oy + nh, resolution), min(ox + nw, resolution)
    out[ys0:ys1, xs0:xs1] = patch[ys0 - oy:ys1 - oy, xs0 - ox:xs1 - ox]
    image = np.clip(np.rint(out), 0, 255).astype(np.uint8)
    return image, CropTransform(box=box, scale=(nw / w, nh / h), offset=(ox, oy))
