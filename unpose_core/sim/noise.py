"""Depth sensor noise: axial noise growing with z^2, dropout near edges and inside, mm quantisation.

Defaults are the parameters fitted on real Kinect depth of LM-O (``noise_model.json`` of
``../shared/data/lmo_scene2``); a RealSense D435 at 0.3-1 m is of the same order.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy import ndimage

if TYPE_CHECKING:
    from unpose_core.interfaces import Float32Array, UInt16Array


@dataclass(frozen=True)
class DepthNoiseModel:
    """sigma_mm(z) = a_mm + b_mm_per_m2 * z_m^2, Bernoulli dropout, rounding to whole mm."""

    a_mm: float = 0.0
    b_mm_per_m2: float = 3.693
    p_missing_edge: float = 0.01528
    """Dropout probability within ``edge_px`` of a label change (object/background/object)."""
    p_missing_interior: float = 0.0105
    edge_px: float = 2.0
    correlation_px: float = 0.0
    """Gaussian correlation length of the axial noise, pixels; 0 = independent per pixel (as fitted). Same
    per-pixel sigma either way."""

    def apply(self, depth_m: Float32Array, labels: UInt16Array, rng: np.random.Generator) -> UInt16Array:
        """Noisy depth in millimetres (0 = no measurement) from a noise-free render."""
        valid = depth_m > 0
        z_mm = depth_m.astype(np.float64) * 1000.0
        sigma = self.a_mm + self.b_mm_per_m2 * (depth_m.astype(np.float64) ** 2)
        unit = rng.normal(0.0, 1.0, depth_m.shape)
        if self.correlation_px > 0:
            unit = ndimage.gaussian_filter(unit, self.correlation_px)
            unit /= max(float(unit.std()), 1e-12)
        noisy = z_mm + unit * sigma
        # label image with "no surface" as its own class, so silhouette edges count as edges
        classes = np.where(valid, labels.astype(np.int64) + 1, 0)
        edge = np.zeros_like(valid)
        for axis in (0, 1):
            diff = np.diff(classes, axis=axis) != 0
            pad = [(0, 0), (0, 0)]
            pad[axis] = (0, 1)
            edge |= np.pad(diff, pad)
            pad[axis] = (1, 0)
            edge |= np.pad(diff, pad)
        near_edge = ndimage.distance_transform_edt(~edge) <= self.edge_px
        p = np.where(near_edge, self.p_missing_edge, self.p_missing_interior)
        drop = rng.random(depth_m.shape) < p
        out = np.rint(noisy)
        out[~valid | drop | (out <= 0) | (out > 65535)] = 0
        return out.astype(np.uint16)
