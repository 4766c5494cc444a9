"""The rendering seam: settings, inputs and outputs shared by every rasterizer backend.

A backend turns activated Gaussians (object frame) and a differentiable ``T_camera_object`` into
colour, depth and silhouette images with gradients to all of them. The default backend is the pure
PyTorch "packed pairs" renderer (:mod:`unpose_core.gaussians.render`), which runs on any device the
field lives on. A gsplat CUDA backend (:mod:`unpose_core.gaussians.gsplat_backend`) plugs in behind
the same :class:`RenderBackend` protocol when CUDA and gsplat are present.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    from torch import Tensor

    from unpose_core.gaussians.pairs import PairList
    from unpose_core.interfaces import CameraIntrinsics


@dataclass(frozen=True)
class RenderSettings:
    """Rasterization constants (the 3DGS / gsplat "classic" defaults, except ``eps2d``)."""

    near: float = 0.01
    """Gaussians whose centre is closer than this (metres, camera z) are not drawn."""
    eps2d: float = 0.1
    """Added to the diagonal of every 2D covariance (pixels^2), the 3DGS low-pass filter. 3DGS and gsplat
    use 0.3; 0.1 (about a one-pixel box filter's 1/12) gave sharper object models in our mapping
    benchmark at no loss in coverage."""
    max_tangent: float = 1.0
    """``x/z`` and ``y/z`` are clamped to this in the projection Jacobian (3DGS: 1.3 tan(fov/2) of the
    rendered image; a fixed value makes a crop render exactly the region of the full image)."""
    sigma_cutoff: float = 3.0
    """A Gaussian touches pixels within this Mahalanobis radius of its projected centre."""
    alpha_min: float = 1.0 / 255.0
    """Contributions with a smaller alpha are skipped."""
    alpha_max: float = 0.99
    """Alpha is clamped to this so that transmittance never reaches 0."""
    transmittance_min: float = 1e-4
    """A pixel stops compositing before the transmittance would fall below this."""
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """RGB in [0, 1] behind the Gaussians: ``color = sum(w c) + (1 - silhouette) * background``."""

    @property
    def log_transmittance_min(self) -> float:
        """``log(transmittance_min)``."""
        return math.log(self.transmittance_min)


@dataclass(frozen=True)
class GaussianTensors:
    """Activated isotropic Gaussians in the object frame, all on one device and dtype."""

    means: Tensor
    """(N, 3) centres, metres."""
    radii: Tensor
    """(N,) standard deviations, metres."""
    colors: Tensor
    """(N, 3) RGB in [0, 1]."""
    opacities: Tensor
    """(N,) in (0, 1)."""

    @property
    def num(self) -> int:
        """Number of Gaussians N."""
        return int(self.means.shape[0])


@dataclass(frozen=True)
class RenderOutput:
    """Images of one render, each (H, W[, 3]) on the field's device, differentiable."""

    color: Tensor
    """(H, W, 3) RGB composited over the background."""
    depth: Tensor
    """(H, W) alpha-weighted sum of the camera z of the Gaussian centres (SplaTAM convention)."""
    silhouette: Tensor
    """(H, W) accumulated alpha in [0, 1]."""
    pairs: PairList | None = None
    """The backend's (pixel, Gaussian) list, to pass back as ``reuse`` for a few iterations."""
    depth_sq: Tensor | None = None
    """(H, W) ``sum w (z - ref)^2`` when requested: with ``depth`` it gives the spread of depths along a ray."""

    def normalized_depth(self, min_silhouette: float = 1e-3) -> Tensor:
        """Depth divided by the silhouette (expected depth of the visible surface), 0 where empty."""
        sil = self.silhouette
        return self.depth / sil.clamp(min=min_silhouette) * (sil > min_silhouette)


class RenderBackend(Protocol):
    """A differentiable rasterizer of isotropic Gaussians."""

    name: str
    """Short name used in configs and logs (``torch``, ``gsplat``)."""

    def render(self, gaussians: GaussianTensors, T_camera_object: Tensor, intrinsics: CameraIntrinsics,
               settings: RenderSettings, reuse: PairList | None = None, *, orthographic: bool = False,
               depth_sq_ref: float | None = None) -> RenderOutput:
        """Render ``gaussians`` seen from a camera at ``T_camera_object`` (4x4, differentiable).

        Args:
            gaussians: Activated Gaussians in the object frame.
            T_camera_object: (4, 4) pose on the Gaussians' device/dtype; gradients flow into it.
            intrinsics: Pinhole camera (distortion ignored); crops are cameras with a shifted principal
                point, see :func:`unpose_core.gaussians.camera.crop_intrinsics`.
            settings: Rasterization constants.
            reuse: Pair list from an earlier render of the same field and image size; backends that
                do not cache anything ignore it.
            orthographic: Orthographic camera (``fx``, ``fy`` in pixels per metre) instead of pinhole.
            depth_sq_ref: If given, also return ``sum w (z - depth_sq_ref)^2``.

        Returns:
            Colour, depth and silhouette images.

        """
        ...
