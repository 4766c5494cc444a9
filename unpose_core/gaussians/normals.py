"""Unoriented surface normals of a field's centres (PCA of each centre's nearest neighbours).

Mapping uses them to keep the colour fit from moving centres off the surface: the render loss's
gradient on a centre is projected onto the local tangent plane (``MappingConfig.centre_motion``), and
only the depth-map surface term moves centres along the normal. Orientation does not matter there.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

if TYPE_CHECKING:
    from unpose_core.interfaces import FloatArray


def estimate_normals(points: FloatArray, k: int = 10) -> FloatArray:
    """(N, 3) unit normals: the least-variance direction of each point's ``k`` nearest neighbours."""
    n = len(points)
    if n < 3:
        return np.tile([0.0, 0.0, 1.0], (n, 1))
    k = min(k, n)
    _, idx = cKDTree(points).query(points, k=k)
    nb = points[idx] - points[idx].mean(axis=1, keepdims=True)  # (N, k, 3)
    cov = np.einsum("nki,nkj->nij", nb, nb)
    _, vecs = np.linalg.eigh(cov)  # ascending eigenvalues
    normals: FloatArray = vecs[:, :, 0]
    return normals
