"""Depth sensor noise for mapping: sigma(z) = a + b z^2, and the per-pixel depth weight it implies.

The depth-map surface term that places the model's surface points is an L1, the negative
log-likelihood of Laplace noise, whose scale grows with the noise: a real pixel's depth counts
``sigma(z_ref) / sigma(z)`` there, 1 at ``reference_depth_m`` and less farther away, so a keyframe
taken at 1 m weighs about a quarter of one at 0.5 m and many distant views average instead of
outvoting a close one. The rendering loss keeps its weights (in its depth terms too the weights cost
the synthetic drill 0.1 dB of held-out PSNR, its views being at 0.4-0.6 m).

Presets (``MappingConfig(depth_noise=SENSOR_PRESETS["realsense_d435"])`` or, in the node graph and
the benchmark, ``--set session.mapping.depth_noise.b_per_m2=...``):

- ``kinect_v1``: fitted on LM-O's real Kinect depth (:class:`unpose_core.sim.noise.DepthNoiseModel`,
  sigma = 3.7 mm at 1 m).
- ``realsense_d435``: the order of what a D435 shows at 0.3-1 m (sigma = 1.6 mm at 0.5 m, 3.5 mm at
  1 m); a unit's own fit is better where it matters.
- ``azure_kinect``: time of flight, nearly flat over 0.5-2 m (sigma = 1.5-2 mm).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from unpose_core.interfaces import Float32Array


@dataclass(frozen=True)
class DepthSensorModel:
    """Axial depth noise sigma(z) = a_m + b_per_m2 z^2 (metres), and how mapping uses it."""

    a_m: float = 0.0
    b_per_m2: float = 0.003693
    """Defaults: ``kinect_v1`` (fitted on LM-O)."""
    reference_depth_m: float = 0.5
    """Depth at which a real pixel's depth weight is 1 (it is capped at 1 nearer)."""
    weigh_depth: bool = True
    """Weigh real keyframes' depth in the surface term by ``sigma(reference) / sigma(z)``; False = 1.
    Measured on LM-O scene 2 (N = 16, known poses, views at 0.6-1.1 m): no change in the surface term
    (glue / eggbox Chamfer 2.51 / 3.70 mm either way); in the rendering loss's depth terms as well it
    gave 2.44 / 3.64 mm but cost the synthetic drill 0.1 dB of held-out PSNR, so it stays out of those."""

    def sigma(self, depth_m: Float32Array) -> Float32Array:
        """Per-pixel noise standard deviation, metres."""
        return (self.a_m + self.b_per_m2 * np.square(depth_m, dtype=np.float32)).astype(np.float32)

    def depth_weight(self, depth_m: Float32Array) -> Float32Array:
        """(H, W) weight in (0, 1] of each pixel's depth (1 where there is no depth: it has no depth term)."""
        if not self.weigh_depth:
            return np.ones(depth_m.shape, np.float32)
        ref = self.a_m + self.b_per_m2 * self.reference_depth_m**2
        sigma = np.maximum(self.sigma(depth_m), np.float32(1e-6))
        weight = np.where(depth_m > 0, np.minimum(ref / sigma, 1.0), 1.0)
        return weight.astype(np.float32)


SENSOR_PRESETS: dict[str, DepthSensorModel] = {
    "kinect_v1": DepthSensorModel(),
    "realsense_d435": DepthSensorModel(a_m=0.001, b_per_m2=0.0025),
    "azure_kinect": DepthSensorModel(a_m=0.0014, b_per_m2=0.0003),
}
