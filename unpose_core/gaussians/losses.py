"""The mapping loss of UnPose (Sec. 3.2), adapted so that new geometry can enter and depth is unbiased.

Paper: ``L = sum_p C(p) [S(p) > 0.99] (|D(p) - D^(p)| + 0.5 |I(p) - I^(p)|)``: certainty-weighted L1 on
depth and colour, counted only where the model already explains the pixel (rendered silhouette S),
with SplaTAM's raw rendered depth ``D = sum w z``. What we do and why (measured on synthetic views):

1. The gate on its own never lets the model grow: a pixel below it gives no gradient, so nothing
   raises its opacity, and a sharp initialisation (radii below one pixel footprint) starts below 0.99
   everywhere. We add ``lambda_s sum_p C(p) (M(p) (1 - S(p)) + F(p) S(p))``, pulling S to 1 inside the
   observed mask M and to 0 on observed free space F (outside the mask, beyond a small border, where
   the sensor sees something behind the model or nothing; pixels with an observation in front of the
   model, i.e. occluders, are ignored).
2. Raw depth ``sum w z`` equals ``S`` times the expected depth, so any ``S < 1`` biases it towards
   the camera; we compare ``D / S`` (``normalize_depth``), which is unbiased at any coverage, and then
   gate at S > 0.5 instead of 0.99. Colour stays raw (``normalize_color`` off) so that border pixels
   learn the mix with the background that a camera records there.
3. On a closed object, the far side shows through holes of the near side; a per-pixel depth L1 of the
   average hides that (near and far average out). ``depth_spread_weight`` adds the RMS distance of
   all the ray's Gaussians to the observed depth, ``sqrt(E_w[(z - D^)^2])``, from the moments
   ``sum w (z - ref)`` and ``sum w (z - ref)^2``, which makes the near surface opaque.

Every term is multiplied by the per-pixel certainty C, so pixels with C = 0 have no influence.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from torch import Tensor

    from unpose_core.gaussians.backend import RenderOutput
    from unpose_core.interfaces import CameraIntrinsics


@dataclass(frozen=True)
class LossConfig:
    """Weights and thresholds of :func:`mapping_loss`."""

    silhouette_gate: float = 0.5
    """Depth and colour count where the rendered silhouette exceeds this. The paper uses 0.99 with
    SplaTAM's raw depth ``sum w z``; with ``normalize_depth`` the comparison is unbiased at any coverage
    and 0.5 only excludes barely covered pixels (0.99 stalled mapping from sharp, sub-pixel inits)."""
    color_weight: float = 0.5
    """Weight of the colour L1 (summed over RGB) relative to the depth L1 in metres (paper: 0.5)."""
    depth_weight: float = 1.0
    """Weight of the depth L1 in metres (paper: 1)."""
    depth_spread_weight: float = 3.0
    """Weight of the RMS distance of the ray's Gaussians to the observed depth (ours; see the module
    docstring); needs renders with ``depth_sq_ref``."""
    surface_weight: float = 0.0
    """Weight of the point-to-depth-map term: the camera z of each visible Gaussian centre against the
    observed depth at its projection (ours; see :func:`surface_loss`)."""
    surface_band_m: float = 0.01
    """Centres farther than this from the observed depth (occluded or outliers) are not pulled."""
    silhouette_weight: float = 0.1
    """Weight of the silhouette term (ours; see the module docstring)."""
    free_space_margin_m: float = 0.01
    """Outside the mask, an observation farther than the model by this much marks free space."""
    free_space_border_px: int = 2
    """Free space starts this many pixels outside the mask: even a perfect model's silhouette spills
    about a Gaussian radius over the object's edge, which should not be penalised."""
    normalize_depth: bool = True
    """Compare the depth divided by the silhouette (expected depth of the surface) instead of the raw
    accumulated ``sum w z`` (paper/SplaTAM), which is biased by ``S < 1``."""
    normalize_color: bool = False
    """Likewise for colour; off by default, so that partly covered border pixels learn the mix with
    the background that a camera records there."""


@dataclass(frozen=True)
class LossTerms:
    """Loss parts of one keyframe, summed over its pixels and divided by the mask area (for logs)."""

    total: float
    depth: float
    color: float
    silhouette: float
    gated_fraction: float
    """Fraction of the mask pixels above the silhouette gate."""


def mapping_loss(out: RenderOutput, color: Tensor, depth: Tensor, mask: Tensor, certainty: Tensor,
                 cfg: LossConfig, depth_ref: float = 0.0) -> tuple[Tensor, LossTerms]:
    """Certainty-weighted, silhouette-gated L1 on depth and colour plus the silhouette term.

    Args:
        out: Render of the keyframe's crop.
        color: (H, W, 3) observed RGB in [0, 1].
        depth: (H, W) observed depth, metres, 0 = none.
        mask: (H, W) bool object mask.
        certainty: (H, W) per-pixel weight C >= 0 (1 for real frames); C = 0 removes a pixel.
        cfg: Weights and thresholds.
        depth_ref: The ``depth_sq_ref`` the render was made with (for the spread term).

    Returns:
        The scalar loss (normalised by the mask area) and its parts as floats.

    """
    sil = out.silhouette
    has_depth = depth > 0
    gate = sil.detach() > cfg.silhouette_gate
    w_depth = certainty * (mask & has_depth & gate)
    w_color = certainty * (mask & gate)
    s_safe = sil.clamp(min=1e-3)
    r_depth = out.depth / s_safe if cfg.normalize_depth else out.depth
    r_color = out.color / s_safe[..., None] if cfg.normalize_color else out.color
    l_depth = (w_depth * (r_depth - depth).abs()).sum()
    l_color = (w_color * (r_color - color).abs().sum(dim=-1)).sum()
    l_spread = sil.new_zeros(())
    if cfg.depth_spread_weight > 0 and out.depth_sq is not None:
        # E_w[(z - D^)^2] from the moments sum w (z - ref) and sum w (z - ref)^2 about ref.
        m1 = out.depth - depth_ref * sil
        t = depth - depth_ref
        e2 = (out.depth_sq - 2.0 * t * m1 + t * t * sil) / s_safe
        l_spread = (w_depth * torch.sqrt(e2.clamp(min=0.0) + 1e-10)).sum()
    model_depth = out.normalized_depth().detach()
    k = cfg.free_space_border_px
    near_mask = mask if k <= 0 else torch.nn.functional.max_pool2d(
        mask[None, None].to(sil.dtype), 2 * k + 1, stride=1, padding=k)[0, 0] > 0
    free = ~near_mask & (~has_depth | (depth > model_depth + cfg.free_space_margin_m))
    l_sil = (certainty * (mask * (1.0 - sil) + free * sil)).sum()
    area = mask.sum().clamp(min=1).to(sil.dtype)
    total = (cfg.depth_weight * l_depth + cfg.depth_spread_weight * l_spread + cfg.color_weight * l_color
             + cfg.silhouette_weight * l_sil) / area
    with_mask = float(mask.sum())
    terms = LossTerms(total=float(total.detach()), depth=float(l_depth.detach() / area),
                      color=float(l_color.detach() / area), silhouette=float(l_sil.detach() / area),
                      gated_fraction=float((gate & mask).sum()) / with_mask if with_mask else 0.0)
    return total, terms


def surface_loss(means: Tensor, T_camera_object: Tensor, intrinsics: CameraIntrinsics, depth: Tensor,
                 mask: Tensor, certainty: Tensor, band_m: float, *, orthographic: bool = False) -> Tensor:
    """Mean certainty-weighted |z - D^(pi(mu))| over the Gaussian centres seen on the observed object.

    Splatting composites centre depths front to back, which biases rendered depth towards the camera
    on slanted surfaces (nearer neighbours are composited first); fitting rendered depth alone then
    pulls every centre behind the surface. This term pins the centres themselves to the measured
    surface: each centre projecting into the object mask within ``band_m`` of the observed depth
    (bilinearly interpolated between valid pixels) is pulled along the camera axis onto it.
    """
    R, t = T_camera_object[:3, :3], T_camera_object[:3, 3]
    pC = means @ R.T + t
    x, y, z = pC.unbind(-1)
    z_safe = z.detach().clamp(min=1e-3)
    if orthographic:
        u, v = intrinsics.fx * x + intrinsics.cx, intrinsics.fy * y + intrinsics.cy
    else:
        u, v = intrinsics.fx * x / z_safe + intrinsics.cx, intrinsics.fy * y / z_safe + intrinsics.cy
    h, w = depth.shape
    # grid_sample with align_corners=True maps -1 / +1 to the centres of the first / last pixels.
    grid = torch.stack([u.detach() / max(w - 1, 1) * 2 - 1, v.detach() / max(h - 1, 1) * 2 - 1], -1)[None, None]
    # Pixels without weight are not measurements: interpolating their depth would leak it into neighbours.
    valid_px = (mask & (depth > 0) & (certainty > 0)).to(depth.dtype)
    stack = torch.stack([depth * valid_px, valid_px, certainty * valid_px])[None]  # (1, 3, H, W)
    sampled = torch.nn.functional.grid_sample(stack, grid, mode="bilinear", align_corners=True)[0, :, 0]  # (3, N)
    d_sum, support, cert = sampled
    full = support > 1 - 1e-4  # all four neighbours are valid object pixels
    d_obs = d_sum / support.clamp(min=1e-6)
    near = (z.detach() - d_obs).abs() < band_m
    weight = (cert / support.clamp(min=1e-6)) * (full & near & (z.detach() > 0))
    n = weight.sum().clamp(min=1.0)
    loss: Tensor = (weight * (z - d_obs).abs()).sum() / n
    return loss
