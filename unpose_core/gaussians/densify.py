"""Where to add Gaussians and which to remove (SplaTAM's rules, for an object field).

Densification adds one Gaussian per selected pixel of a keyframe, where the model is missing
(rendered silhouette < ``silhouette_threshold``) or where the observation lies in front of the model
by more than ``depth_error_factor`` x the median depth error (new surface in front of old). Pruning
removes nearly transparent Gaussians and ones whose radius outgrows the object.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from torch import Tensor

    from unpose_core.gaussians.field import GaussianField


@dataclass(frozen=True)
class DensifyRule:
    """Thresholds of :func:`densify_mask`."""

    silhouette_threshold: float = 0.5
    """Pixels rendered with less accumulated alpha are unexplained by the model."""
    depth_error_factor: float = 5.0
    """Observed depth this many median depth errors in front of the render is new surface (SplaTAM: 50,
    for rooms; objects need a tighter margin to catch back surfaces showing through holes)."""
    min_depth_error_m: float = 0.002
    """Floor of that margin, metres, so that a near-perfect model does not densify on noise."""
    max_depth_error_m: float = 0.01
    """Ceiling of that margin, metres: when most of a view is new (the far side of the object), the
    median error is large and SplaTAM's relative margin alone would add nothing."""


@dataclass(frozen=True)
class PruneRule:
    """Thresholds of :func:`prune_keep_mask`."""

    min_opacity: float = 0.005
    """Gaussians less opaque than this are removed (SplaTAM)."""
    max_radius_fraction: float = 0.1
    """Gaussians with a radius above this fraction of the field's extent are removed (SplaTAM: 0.1 x
    scene radius)."""
    max_radius_m: float = 0.05
    """Absolute upper bound on a radius, metres."""


@torch.no_grad()
def densify_mask(silhouette: Tensor, rendered_depth: Tensor, observed_depth: Tensor, observed_mask: Tensor,
                 rule: DensifyRule) -> Tensor:
    """(H, W) bool: pixels of the observed object (mask and depth > 0) that should get a new Gaussian.

    ``rendered_depth`` is the silhouette-normalised render depth (expected depth of the surface).
    """
    valid = observed_mask & (observed_depth > 0)
    missing = silhouette < rule.silhouette_threshold
    err = (observed_depth - rendered_depth).abs()
    if bool(valid.any()):
        median = float(err[valid].median())
        margin = min(max(rule.depth_error_factor * median, rule.min_depth_error_m), rule.max_depth_error_m)
        in_front = (rendered_depth > observed_depth) & (err > margin)
    else:
        in_front = torch.zeros_like(valid)
    return valid & (missing | in_front)


@torch.no_grad()
def prune_keep_mask(field: GaussianField, rule: PruneRule) -> Tensor:
    """(N,) bool of the Gaussians to keep."""
    g = field.activated()
    keep = g.opacities >= rule.min_opacity
    if field.num > 1:
        centre = g.means.median(dim=0)[0]
        dist = (g.means - centre).norm(dim=1).sort()[0]
        extent = float(dist[int(0.98 * (field.num - 1))])  # robust object radius (floaters excluded)
        limit = min(rule.max_radius_fraction * max(extent, 1e-3), rule.max_radius_m)
        keep &= g.radii <= limit
    return keep
