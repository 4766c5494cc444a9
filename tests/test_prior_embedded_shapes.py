"""Synthetic single views of analytic shapes for the prior's tests, and checks of the tools themselves.

Other prior tests import the builders from here (``tests/`` is on ``sys.path`` through ``conftest``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from unpose_core._open3d import o3d
from unpose_core.geometry.pointcloud import backproject, transform
from unpose_core.interfaces import CameraIntrinsics
from unpose_core.prior.embedded.raycast import render_orthographic
from unpose_core.prior.errors import PriorError
from unpose_core.prior.interface import OrthographicCamera, PriorInput
from unpose_core.sim.mesh import TexturedMesh
from unpose_core.sim.render import render_rgbd
from unpose_core.sim.trajectory import look_at

INTR = CameraIntrinsics(640, 480, 615.0, 615.0, 319.5, 239.5)


def _textured(m: o3d.geometry.TriangleMesh, name: str) -> TexturedMesh:
    v = np.asarray(m.vertices, dtype=np.float64)
    col = (np.clip(0.5 + 0.5 * np.sin(v * 40.0), 0.0, 1.0) * 255).astype(np.uint8)
    return TexturedMesh(v, np.asarray(m.triangles, dtype=np.int32), vertex_colors=col, name=name)


def box_mesh(w: float = 0.12, h: float = 0.08, d: float = 0.05) -> TexturedMesh:
    """A box centred at the origin, vertex-coloured."""
    m = o3d.geometry.TriangleMesh.create_box(w, h, d)
    m.translate([-w / 2, -h / 2, -d / 2])
    return _textured(m.subdivide_midpoint(2), "box")


def cylinder_mesh(r: float = 0.04, h: float = 0.12) -> TexturedMesh:
    """A cylinder along z centred at the origin, vertex-coloured."""
    return _textured(o3d.geometry.TriangleMesh.create_cylinder(r, h, resolution=48, split=6), "cylinder")


def l_shape_mesh() -> TexturedMesh:
    """Two boxes forming an L (no mirror symmetry): for pose-convention tests."""
    a = o3d.geometry.TriangleMesh.create_box(0.12, 0.04, 0.05)
    b = o3d.geometry.TriangleMesh.create_box(0.04, 0.10, 0.05)
    m = a + b
    m.translate([-0.06, -0.05, -0.025])
    return _textured(m.subdivide_midpoint(2), "l_shape")


@dataclass(frozen=True)
class Scene:
    """One rendered view of one mesh."""

    mesh: TexturedMesh
    inp: PriorInput
    T_camera_object: np.ndarray

    def observed_points(self) -> np.ndarray:
        """P0 at full resolution."""
        return backproject(self.inp.depth, self.inp.intrinsics, self.inp.mask)[0]

    def gt_points(self, n: int = 20_000) -> np.ndarray:
        """Surface samples in the camera frame."""
        return transform(self.T_camera_object, self.mesh.sample_surface(n, seed=1)[0])


def render_scene(mesh: TexturedMesh, eye: tuple[float, float, float], up: tuple[float, float, float] = (0, 0, 1),
                 table: bool = True) -> Scene:
    """The mesh (object frame = world, z up) seen from ``eye``, on a table under it."""
    T_wc = look_at(np.asarray(eye, dtype=np.float64), np.zeros(3), np.asarray(up, dtype=np.float64))
    T_co = np.linalg.inv(T_wc)
    static = []
    if table:
        z = float(mesh.vertices[:, 2].min()) - 5e-4
        v = np.array([[-1, -1, z], [1, -1, z], [1, 1, z], [-1, 1, z]], dtype=np.float64)
        slab = TexturedMesh(v, np.array([[0, 1, 2], [0, 2, 3]], np.int32), vertex_colors=np.full((4, 3), 90, np.uint8))
        static = [(slab, T_co)]
    r = render_rgbd({1: mesh}, {1: T_co}, INTR, static=static)
    return Scene(mesh, PriorInput(r.color, r.depth, r.labels == 1, INTR), T_co)


def test_orthographic_raycast_of_a_box_has_its_size_and_depth() -> None:
    cam = OrthographicCamera(0.2, 200)  # 1 mm pixels
    T = np.eye(4)
    T[2, 3] = 0.5
    out = render_orthographic(box_mesh(0.1, 0.06, 0.04), T, cam)
    assert out.mask.sum() == pytest.approx(100 * 60, rel=0.05)
    assert float(np.median(out.depth[out.mask])) == pytest.approx(0.48, abs=1e-4)  # front face at 0.5 - 0.02


def test_orthographic_camera_unprojects_what_it_projects() -> None:
    cam = OrthographicCamera(0.3, 256)
    depth = np.full((256, 256), 0.7, np.float32)
    pts = cam.unproject(depth)
    uv, z = cam.project(pts.reshape(-1, 3))
    grid = np.stack(np.meshgrid(np.arange(256), np.arange(256)), -1).reshape(-1, 2)
    np.testing.assert_allclose(uv, grid, atol=1e-9)
    np.testing.assert_allclose(z, 0.7, atol=1e-6)
    assert cam.intrinsics().fx == pytest.approx(256 / 0.3)
    assert cam.center_px == 127.5


def test_prior_input_rejects_images_of_different_shapes() -> None:
    with pytest.raises(PriorError, match="disagree"):
        PriorInput(np.zeros((480, 640, 3), np.uint8), np.zeros((480, 640), np.float32), np.zeros((48, 64), bool), INTR)


def test_prior_input_crop_box_restricts_the_mask() -> None:
    mask = np.ones((480, 640), bool)
    inp = PriorInput(np.zeros((480, 640, 3), np.uint8), np.zeros((480, 640), np.float32), mask, INTR,
                     crop_box=(10, 20, 30, 40))
    assert inp.object_mask().sum() == 30 * 40
