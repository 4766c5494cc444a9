"""Orthographic ray casting of meshes into a prior view: the ground truth of the prior's views.

Used by the prior's benchmark and tests to compare a view's depth with the true surface seen by the
same orthographic camera (:class:`unpose_core.prior.interface.OrthographicCamera`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from unpose_core._open3d import o3d

if TYPE_CHECKING:
    from unpose_core.interfaces import Float32Array, FloatArray, UInt8Array
    from unpose_core.prior.interface import BoolArray, OrthographicCamera
    from unpose_core.sim.mesh import TexturedMesh


@dataclass(frozen=True)
class OrthographicRender:
    """A mesh seen by an orthographic view camera."""

    depth: Float32Array
    """(S, S) depth along the view axis, metres, 0 = no hit."""
    mask: BoolArray
    """(S, S) pixels that hit the mesh."""
    color: UInt8Array
    """(S, S, 3) RGB, 0 where nothing is hit."""


def render_orthographic(mesh: TexturedMesh, T_view_mesh: FloatArray, camera: OrthographicCamera) -> OrthographicRender:
    """Cast one ray per pixel along the view axis from the view camera's plane (z = 0)."""
    verts = (mesh.vertices @ T_view_mesh[:3, :3].T + T_view_mesh[:3, 3]).astype(np.float32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor.from_numpy(verts), o3d.core.Tensor.from_numpy(mesh.triangles.astype(np.uint32)))
    S = camera.size
    px = (np.arange(S, dtype=np.float64) - camera.center_px) * camera.pixel_size
    xx, yy = np.meshgrid(px, px)
    z0 = min(float(verts[:, 2].min()) - 1.0, 0.0)  # start behind everything so hits are never missed
    rays = np.zeros((S * S, 6), dtype=np.float32)
    rays[:, 0], rays[:, 1], rays[:, 2], rays[:, 5] = xx.ravel(), yy.ravel(), z0, 1.0
    hit = scene.cast_rays(o3d.core.Tensor.from_numpy(rays))
    t = hit["t_hit"].numpy()
    valid = np.isfinite(t)
    depth = np.where(valid, t + z0, 0.0).astype(np.float32).reshape(S, S)
    color = np.zeros((S * S, 3), dtype=np.uint8)
    prim = hit["primitive_ids"].numpy().astype(np.int64)
    bary = hit["primitive_uvs"].numpy()
    color[valid] = mesh.colors_at(prim[valid], bary[valid])
    return OrthographicRender(depth, valid.reshape(S, S), color.reshape(S, S, 3))
