"""Projection of isotropic 3D Gaussians into a pinhole image (EWA splatting, as 3DGS / gsplat).

A Gaussian with centre ``p_C = (x, y, z)`` in the camera frame and radius (standard deviation) ``r``
has the 2D covariance ``r^2 J J^T + eps2d I`` with the Jacobian ``J`` of the perspective projection;
for an isotropic 3D covariance the rotation drops out:
``cov_xx = r^2 (fx/z)^2 (1 + tx^2)``, ``cov_xy = r^2 (fx/z)(fy/z) tx ty``, ``cov_yy = r^2 (fy/z)^2 (1 + ty^2)``
with ``tx = x/z``, ``ty = y/z`` clamped to ``settings.max_tangent`` (3DGS clamps to 1.3 x the tangent
of the half field of view, for stability; a fixed bound keeps crops identical to full renders).

Orthographic cameras (the prior's virtual views) map ``u = fx x + cx``, ``v = fy y + cy`` with
``fx``, ``fy`` in pixels per metre; their 2D covariance is ``r^2 diag(fx^2, fy^2) + eps2d I`` and
depth is still the camera z.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from torch import Tensor

    from unpose_core.gaussians.backend import GaussianTensors, RenderSettings
    from unpose_core.interfaces import CameraIntrinsics

@dataclass(frozen=True)
class Projected:
    """Per-Gaussian 2D quantities (all (N,)), differentiable w.r.t. the Gaussians and the pose."""

    u: Tensor
    """Projected centre, column (pixel centres at integers)."""
    v: Tensor
    """Projected centre, row."""
    conic_a: Tensor
    """Inverse 2D covariance ``[[a, b], [b, c]]``: ``q = a dx^2 + 2 b dx dy + c dy^2``."""
    conic_b: Tensor
    conic_c: Tensor
    cov_xx: Tensor
    """Diagonal of the 2D covariance, pixels^2 (bounding boxes)."""
    cov_yy: Tensor
    depth: Tensor
    """Camera z of the centre, metres."""
    in_front: Tensor
    """(N,) bool, ``depth > near``."""


def project(gaussians: GaussianTensors, T_camera_object: Tensor, intrinsics: CameraIntrinsics,
            settings: RenderSettings, *, orthographic: bool = False) -> Projected:
    """Project the Gaussians' centres and covariances into the image of ``intrinsics``."""
    R, t = T_camera_object[:3, :3], T_camera_object[:3, 3]
    pC = gaussians.means @ R.T + t  # (N, 3) centres in the camera frame
    x, y, z = pC.unbind(-1)
    in_front = z > settings.near
    if orthographic:
        r2 = gaussians.radii * gaussians.radii
        cov_xx = r2 * intrinsics.fx ** 2 + settings.eps2d
        cov_yy = r2 * intrinsics.fy ** 2 + settings.eps2d
        zero = torch.zeros_like(cov_xx)
        return Projected(u=intrinsics.fx * x + intrinsics.cx, v=intrinsics.fy * y + intrinsics.cy,
                         conic_a=1.0 / cov_xx, conic_b=zero, conic_c=1.0 / cov_yy, cov_xx=cov_xx, cov_yy=cov_yy,
                         depth=z, in_front=in_front)
    z_safe = torch.where(in_front, z, torch.ones_like(z))
    inv_z = 1.0 / z_safe
    tx, ty = x * inv_z, y * inv_z
    u = intrinsics.fx * tx + intrinsics.cx
    v = intrinsics.fy * ty + intrinsics.cy
    lim = settings.max_tangent
    tx_c, ty_c = tx.clamp(-lim, lim), ty.clamp(-lim, lim)
    r2 = gaussians.radii * gaussians.radii
    jx, jy = intrinsics.fx * inv_z, intrinsics.fy * inv_z
    cov_xx = r2 * jx * jx * (1.0 + tx_c * tx_c) + settings.eps2d
    cov_xy = r2 * jx * jy * tx_c * ty_c
    cov_yy = r2 * jy * jy * (1.0 + ty_c * ty_c) + settings.eps2d
    inv_det = 1.0 / (cov_xx * cov_yy - cov_xy * cov_xy)
    return Projected(u=u, v=v, conic_a=cov_yy * inv_det, conic_b=-cov_xy * inv_det, conic_c=cov_xx * inv_det,
                     cov_xx=cov_xx, cov_yy=cov_yy, depth=z, in_front=in_front)
