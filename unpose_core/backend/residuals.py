"""Residuals of pose-graph edges, their Jacobians, and the Huber weights the graph reweights them with.

Jacobians are for GTSAM's right perturbation ``T Exp(xi)``, ``xi = (omega, v)``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from unpose_core.interfaces import FloatArray


def skew(p: FloatArray) -> FloatArray:
    """(M, 3, 3) cross-product matrices."""
    S = np.zeros((len(p), 3, 3))
    S[:, 0, 1], S[:, 0, 2] = -p[:, 2], p[:, 1]
    S[:, 1, 0], S[:, 1, 2] = p[:, 2], -p[:, 0]
    S[:, 2, 0], S[:, 2, 1] = -p[:, 1], p[:, 0]
    return S


def point_jacobian(R: FloatArray, X: FloatArray, s: FloatArray) -> FloatArray:
    """(3M, 6) d(s * (R X + t)) / d xi for GTSAM's right perturbation ``T Exp(xi)``, ``xi = (omega, v)``."""
    J = np.empty((len(X), 3, 6))
    J[:, :, :3] = -np.einsum("ab,mbc->mac", R, skew(X))
    J[:, :, 3:] = R[None]
    return (J * s[:, None, None]).reshape(-1, 6)


def plane_jacobians(Ri: FloatArray, Rj: FloatArray, Xi: FloatArray, Xj: FloatArray, n: FloatArray,
                     a: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(M, 6) d r / d xi_i and d r / d xi_j of ``r = (R_i n) . a``, ``a = T_i X_i - T_j X_j`` (right perturbation).

    ``T_i Exp(xi)`` turns both ``X_i`` and ``n`` with the camera, hence the two rotation terms for node i.
    """
    m = n @ Ri.T
    Ji = np.concatenate([np.cross(n, a @ Ri) + np.cross(Xi, n), n], axis=1)
    mj = m @ Rj
    Jj = np.concatenate([-np.cross(Xj, mj), -mj], axis=1)
    return Ji, Jj


def residuals(X_i: FloatArray, X_j: FloatArray, n_i: FloatArray | None, Ti: FloatArray, Tj: FloatArray,
              ) -> FloatArray:
    """(M, 3) point residuals ``T_i X_i - T_j X_j``, or with normals ``n_i`` (M, 1) point-to-plane ones."""
    a = _difference(X_i, X_j, Ti, Tj)
    return a if n_i is None else _along(n_i, Ti, a)[:, None]


def _difference(X_i: FloatArray, X_j: FloatArray, Ti: FloatArray, Tj: FloatArray) -> FloatArray:
    d: FloatArray = (X_i @ Ti[:3, :3].T + Ti[:3, 3]) - (X_j @ Tj[:3, :3].T + Tj[:3, 3])
    return d


def _along(n_i: FloatArray, Ti: FloatArray, a: FloatArray) -> FloatArray:
    r: FloatArray = np.einsum("mk,mk->m", n_i @ Ti[:3, :3].T, a)
    return r


def whitened(X_i: FloatArray, X_j: FloatArray, n_i: FloatArray | None, Ti: FloatArray, Tj: FloatArray,
             s: FloatArray, *, jacobians: bool) -> tuple[FloatArray, FloatArray | None, FloatArray | None]:
    """An edge's residuals times ``s`` (flat) and, when asked, their Jacobians for nodes i and j.

    Point residuals ``T_i X_i - T_j X_j`` (3 per match), or with normals ``n_i`` (camera i) the
    point-to-plane ``(R_i n_i) . (T_i X_i - T_j X_j)`` (1 per match).
    """
    a = _difference(X_i, X_j, Ti, Tj)
    if n_i is not None:
        r = _along(n_i, Ti, a) * s
        if not jacobians:
            return r, None, None
        Ji, Jj = plane_jacobians(Ti[:3, :3], Tj[:3, :3], X_i, X_j, n_i, a)
        return r, Ji * s[:, None], Jj * s[:, None]
    r = (a * s[:, None]).ravel()
    if not jacobians:
        return r, None, None
    return r, point_jacobian(Ti[:3, :3], X_i, s), -point_jacobian(Tj[:3, :3], X_j, s)


def huber_weight(e: FloatArray, k: float) -> FloatArray:
    """IRLS weight of whitened residual norms ``e`` under a Huber loss with threshold ``k``."""
    return np.where(e <= k, 1.0, k / np.maximum(e, 1e-12))


def huber_rho(e: FloatArray, k: float) -> FloatArray:
    """Huber loss of whitened residual norms ``e``."""
    return np.where(e <= k, 0.5 * e * e, k * e - 0.5 * k * k)
