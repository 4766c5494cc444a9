"""SE(3) exponential map in torch, differentiable everywhere including at the identity.

Convention: a twist ``xi = (v, omega)`` (6,), translation part first, then rotation, matching the
``x y z rx ry rz`` order of ROS pose covariances. A pose increment is applied on the right:
``T = T_init @ exp(xi)``, so for ``T_camera_object`` the increment lives in the object frame.
"""

from __future__ import annotations

import torch
from torch import Tensor

_SMALL_ANGLE_SQ = 1e-6
"""Below this squared angle (rad^2) the Taylor series (to theta^4) is used; its error is < 1e-16."""


def hat(omega: Tensor) -> Tensor:
    """Skew-symmetric (3, 3) matrix of a 3-vector, ``hat(w) @ p == cross(w, p)``."""
    zero = omega.new_zeros(())
    wx, wy, wz = omega.unbind(-1)
    return torch.stack([torch.stack([zero, -wz, wy]), torch.stack([wz, zero, -wx]),
                        torch.stack([-wy, wx, zero])])


def se3_exp(xi: Tensor) -> Tensor:
    """4x4 homogeneous transform ``exp(xi^)`` of a twist ``xi = (v, omega)`` (6,).

    Rodrigues: ``R = I + A W + B W^2``, ``t = (I + B W + C W^2) v`` with ``W = hat(omega)``,
    ``A = sin(th)/th``, ``B = (1 - cos th)/th^2``, ``C = (th - sin th)/th^3``. The coefficients are
    computed from ``th^2`` so that the gradient at ``omega = 0`` is finite and exact.
    """
    v, omega = xi[:3], xi[3:]
    theta_sq = (omega * omega).sum()
    small = theta_sq < _SMALL_ANGLE_SQ
    # Taylor series in theta^2 near zero; closed form elsewhere (with a safe argument where unused).
    t2 = theta_sq
    a_small = 1.0 - t2 / 6.0 + t2 * t2 / 120.0
    b_small = 0.5 - t2 / 24.0 + t2 * t2 / 720.0
    c_small = 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0
    safe_sq = torch.where(small, torch.ones_like(theta_sq), theta_sq)
    theta = safe_sq.sqrt()
    sin_t, cos_t = theta.sin(), theta.cos()
    a_big = sin_t / theta
    b_big = (1.0 - cos_t) / safe_sq
    c_big = (theta - sin_t) / (safe_sq * theta)
    a = torch.where(small, a_small, a_big)
    b = torch.where(small, b_small, b_big)
    c = torch.where(small, c_small, c_big)
    W = hat(omega)
    W2 = W @ W
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device)
    R = eye + a * W + b * W2
    V = eye + b * W + c * W2
    t = V @ v
    bottom = torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=xi.dtype, device=xi.device)
    return torch.cat([torch.cat([R, t[:, None]], dim=1), bottom], dim=0)


def apply_increment(T_init: Tensor, xi: Tensor | None) -> Tensor:
    """``T_init @ exp(xi)``; ``T_init`` itself when ``xi`` is None."""
    if xi is None:
        return T_init
    return T_init @ se3_exp(xi.to(T_init.dtype))
