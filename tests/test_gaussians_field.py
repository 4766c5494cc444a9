"""Gaussian field: RGB-D initialisation, arrays, save/load, PLY exports."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import pytest
import torch

from unpose_core.gaussians import (
    FieldFileError,
    GaussianField,
    render,
    write_gaussian_ply,
    write_point_cloud_ply,
)
from unpose_core.interfaces import CameraIntrinsics

if TYPE_CHECKING:
    from pathlib import Path

INTR = CameraIntrinsics(128, 96, 150.0, 150.0, 63.5, 47.5)
RADIUS = 0.06


pytestmark = pytest.mark.usefixtures("single_torch_thread")


def look_at(eye: np.ndarray) -> np.ndarray:
    """T_object_camera of an optical-frame camera at ``eye`` looking at the object origin."""
    z = -eye / np.linalg.norm(eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, eye
    return T


def sphere_view(T_object_camera: np.ndarray, intr: CameraIntrinsics = INTR) -> tuple[np.ndarray, ...]:
    """Ray-cast a smoothly textured sphere of RADIUS at the origin: colour, depth, mask."""
    u, v = np.meshgrid(np.arange(intr.width), np.arange(intr.height))
    d_c = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u, dtype=float)], -1)
    d = d_c @ T_object_camera[:3, :3].T
    o = T_object_camera[:3, 3]
    a, b, c = (d * d).sum(-1), d @ o, o @ o - RADIUS**2
    disc = b * b - a * c
    hit = disc > 0
    t = np.where(hit, (-b - np.sqrt(np.maximum(disc, 0))) / a, 0.0)
    p = o + t[..., None] * d
    theta, phi = np.arccos(np.clip(p[..., 2] / RADIUS, -1, 1)), np.arctan2(p[..., 1], p[..., 0])
    rgb = np.stack([0.5 + 0.4 * np.sin(3 * phi), 0.5 + 0.4 * np.cos(4 * theta),
                    0.5 + 0.3 * np.sin(2 * phi + theta)], -1)
    color = np.where(hit[..., None], np.round(rgb * 255), 0).astype(np.uint8)
    return color, np.where(hit, t, 0.0).astype(np.float32), hit


@pytest.mark.parametrize(("radius_scale", "max_error_px", "min_psnr"), [(1.0, 0.9, 27.0), (0.5, 0.3, 35.0)])
def test_init_from_rgbd_then_render_reproduces_the_input(radius_scale: float, max_error_px: float,
                                                         min_psnr: float) -> None:
    T_oc = look_at(np.array([0.3, 0.1, 0.15]))
    color, depth, mask = sphere_view(T_oc)
    field = GaussianField.from_rgbd(color, depth, mask, INTR, T_oc, opacity=0.99, radius_scale=radius_scale)
    assert field.num == int(mask.sum())
    with torch.no_grad():
        out = render(field, INTR, np.linalg.inv(T_oc))
    inner = mask & (np.abs(np.gradient(depth.astype(float))[0]) < 0.002)  # away from the sphere's rim
    footprint = float(np.median(depth[inner])) / INTR.fx  # metres per pixel
    err = np.abs(out.normalized_depth().numpy() - depth)[inner]
    # Centre depths are composited front to back, so neighbours nearer the camera weigh more on a slanted
    # surface: the render is biased towards the camera by a fraction of a pixel footprint that grows with
    # the radius.
    assert np.median(err) < max_error_px * footprint
    assert float(out.silhouette.numpy()[inner].min()) > 0.99
    psnr = 10 * np.log10(1 / ((out.color.numpy() - color / 255.0) ** 2)[inner].mean())
    assert psnr > min_psnr


def test_init_budget_subsamples_pixels_and_grows_radii() -> None:
    T_oc = look_at(np.array([0.3, 0.0, 0.0]))
    color, depth, mask = sphere_view(T_oc)
    full = GaussianField.from_rgbd(color, depth, mask, INTR, T_oc)
    half = GaussianField.from_rgbd(color, depth, mask, INTR, T_oc, budget=full.num // 4, seed=1)
    assert half.num == full.num // 4
    ratio = float(half.activated().radii.median() / full.activated().radii.median())
    assert ratio == pytest.approx(2.0, rel=0.1)
    # every centre lies on the sphere (back-projection and pose are consistent)
    np.testing.assert_allclose(np.linalg.norm(half.to_arrays().means, axis=1), RADIUS, atol=2e-4)


def test_no_valid_pixel_gives_an_empty_field() -> None:
    empty = GaussianField.from_rgbd(np.zeros((4, 5, 3), np.uint8), np.zeros((4, 5), np.float32), None,
                                    CameraIntrinsics(5, 4, 5.0, 5.0, 2.0, 1.5), np.eye(4))
    assert empty.num == 0
    assert len(empty.to_arrays()) == 0


def small_field(n: int = 50) -> GaussianField:
    rng = np.random.default_rng(0)
    return GaussianField.from_points(rng.normal(size=(n, 3)) * 0.05, rng.random((n, 3)), rng.random(n) * 0.01 + 1e-3,
                                     opacity=0.7)


def test_to_arrays_are_float32_activated_values() -> None:
    field = small_field()
    a = field.to_arrays()
    assert [x.dtype for x in (a.means, a.radii, a.colors, a.opacities)] == [np.float32] * 4
    assert a.means.shape == (50, 3)
    assert a.radii.shape == (50,)
    np.testing.assert_allclose(a.opacities, 0.7, rtol=1e-6)
    back = GaussianField.from_arrays(a)
    np.testing.assert_allclose(back.to_arrays().radii, a.radii, rtol=1e-6)


def test_save_load_roundtrip(tmp_path: Path) -> None:
    field = small_field()
    with torch.no_grad():
        field.opacity_logits[:5] = -3.0
    path = tmp_path / "object_7.npz"
    field.save(path)
    loaded = GaussianField.load(path)
    for name, tensor in field.parameters().items():
        torch.testing.assert_close(loaded.parameters()[name], tensor, rtol=0, atol=0)


def test_loading_a_missing_or_corrupt_file_raises(tmp_path: Path) -> None:
    with pytest.raises(FieldFileError, match="cannot read"):
        GaussianField.load(tmp_path / "absent.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip file")
    with pytest.raises(FieldFileError, match="cannot read"):
        GaussianField.load(bad)
    wrong = tmp_path / "wrong.npz"
    np.savez(wrong, format_version=np.int64(99))
    with pytest.raises(FieldFileError, match="version 99"):
        GaussianField.load(wrong)


def test_inconsistent_parameter_shapes_are_rejected() -> None:
    with pytest.raises(FieldFileError, match="log_radii"):
        GaussianField(torch.zeros(3, 3), torch.zeros(2, 1), torch.zeros(3, 3), torch.zeros(3, 1))


def test_ply_exports_are_readable_by_open3d(tmp_path: Path) -> None:
    from unpose_core._open3d import o3d  # noqa: PLC0415

    field = small_field()
    with torch.no_grad():
        field.opacity_logits[:10] = -5.0  # below the point cloud's opacity threshold
    gs_path, pc_path = tmp_path / "splat.ply", tmp_path / "cloud.ply"
    write_gaussian_ply(field, gs_path)
    assert write_point_cloud_ply(field, pc_path, min_opacity=0.5) == 40
    header = gs_path.read_bytes().split(b"end_header")[0].decode()
    for prop in ("x", "nx", "f_dc_0", "f_dc_2", "opacity", "scale_0", "scale_2", "rot_0", "rot_3"):
        assert f"property float {prop}\n" in header
    assert "binary_little_endian" in header
    splat = o3d.io.read_point_cloud(str(gs_path))
    np.testing.assert_allclose(np.asarray(splat.points), field.to_arrays().means, atol=1e-7)
    cloud = o3d.io.read_point_cloud(str(pc_path))
    assert len(cloud.points) == 40
    assert cloud.has_colors()
    np.testing.assert_allclose(np.asarray(cloud.colors), field.to_arrays().colors[10:], atol=1 / 255)
