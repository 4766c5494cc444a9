"""Procedural test data for the backend, which needs no files, so tests always run.

A box with a random multi-scale texture (or a curved, bumpy blob with random vertex colours: its
depth constrains ICP in every direction, a box's two visible faces do not), rendered as real
(pinhole) and virtual (orthographic, prior-like) keyframes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from unpose_core._open3d import cpu_tensor, o3d
from unpose_core.geometry.pointcloud import invert
from unpose_core.interfaces import CameraIntrinsics
from unpose_core.sim.mesh import TexturedMesh
from unpose_core.sim.render import render_rgbd
from unpose_core.sim.trajectory import look_at

if TYPE_CHECKING:
    import numpy.typing as npt

    from unpose_core.interfaces import Float32Array, FloatArray, UInt8Array
    from unpose_core.sim.noise import DepthNoiseModel

DEFAULT_INTRINSICS = CameraIntrinsics(640, 480, 600.0, 600.0, 319.5, 239.5)
"""A RealSense-like colour camera."""


@dataclass(frozen=True)
class SimKeyframe:
    """A rendered keyframe with ground truth; same fields as ``gaussians.keyframe.Keyframe`` (no torch)."""

    color: UInt8Array
    depth: Float32Array
    mask: npt.NDArray[np.bool_]
    intrinsics: CameraIntrinsics
    T_object_camera: FloatArray
    """Ground-truth camera pose in the object frame."""
    certainty: Float32Array | None = None
    is_virtual: bool = False
    orthographic: bool = False


def noise_texture(size: int, seed: int = 0) -> UInt8Array:
    """(size, size, 3) RGB blobs at several scales plus random disks: plenty of SIFT corners."""
    rng = np.random.default_rng(seed)
    img = np.zeros((size, size, 3), np.float32)
    for sigma, weight in ((12.0, 1.0), (5.0, 0.8), (2.5, 0.6)):
        layer = rng.normal(size=(size, size, 3)).astype(np.float32)
        layer = np.asarray(cv2.GaussianBlur(layer, (0, 0), sigma), dtype=np.float32)
        img += weight * layer / (layer.std() + 1e-9)
    scaled = (img - img.min()) / (img.max() - img.min() + 1e-9) * 255.0
    out = np.ascontiguousarray(scaled.astype(np.uint8))
    for _ in range(size // 8):
        c = (int(rng.integers(0, size)), int(rng.integers(0, size)))
        col = tuple(int(x) for x in rng.integers(0, 256, 3))
        cv2.circle(out, c, int(rng.integers(4, size // 20 + 5)), col, -1)
    return out


def textured_box(size_m: tuple[float, float, float] = (0.12, 0.09, 0.07), tile_px: int = 256,
                 seed: int = 0) -> TexturedMesh:
    """A box centred at the origin whose six faces carry different tiles of one noise texture atlas."""
    hx, hy, hz = (s / 2.0 for s in size_m)
    # Each face: 4 corners (counter-clockwise seen from outside) on a plane of the box.
    faces = [
        [(hx, -hy, -hz), (hx, hy, -hz), (hx, hy, hz), (hx, -hy, hz)],
        [(-hx, hy, -hz), (-hx, -hy, -hz), (-hx, -hy, hz), (-hx, hy, hz)],
        [(hx, hy, -hz), (-hx, hy, -hz), (-hx, hy, hz), (hx, hy, hz)],
        [(-hx, -hy, -hz), (hx, -hy, -hz), (hx, -hy, hz), (-hx, -hy, hz)],
        [(-hx, -hy, hz), (hx, -hy, hz), (hx, hy, hz), (-hx, hy, hz)],
        [(-hx, hy, -hz), (hx, hy, -hz), (hx, -hy, -hz), (-hx, -hy, -hz)],
    ]
    texture = noise_texture(tile_px * 3, seed)[: tile_px * 2]  # 3 x 2 tiles
    th, tw = texture.shape[:2]
    vertices: list[tuple[float, float, float]] = []
    triangles: list[list[int]] = []
    uvs: list[list[tuple[float, float]]] = []
    for k, corners in enumerate(faces):
        u0, v0 = (k % 3) / 3.0, (k // 3) / 2.0
        du, dv = 1.0 / 3.0 - 1.0 / tw, 0.5 - 1.0 / th
        corner_uv = [(u0, v0), (u0 + du, v0), (u0 + du, v0 + dv), (u0, v0 + dv)]
        base = len(vertices)
        vertices += corners
        for tri in ((0, 1, 2), (0, 2, 3)):
            triangles.append([base + i for i in tri])
            uvs.append([corner_uv[i] for i in tri])
    return TexturedMesh(np.asarray(vertices, np.float64), np.asarray(triangles, np.int32),
                        np.asarray(uvs, np.float32), texture, name="noise_box")


def bumpy_blob(radius_m: float = 0.05, bumps: float = 0.4, frequency: float = 5.0, resolution: int = 64,
               seed: int = 0) -> TexturedMesh:
    """A closed, curved, asymmetric shape: a sphere whose radius varies by a few random harmonics."""
    rng = np.random.default_rng(seed)
    sphere = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=resolution)
    d = np.asarray(sphere.vertices)
    scale = np.ones(len(d))
    for _ in range(4):  # a few waves a few centimetres long: smooth at the scale of a depth pixel
        k = rng.normal(size=3) * frequency
        scale += bumps / 4 * np.sin(d @ k + rng.uniform(0, 2 * np.pi))
    axes = np.array([1.0, 0.8, 0.65])  # elongated, so no two views look alike
    vertices = d * scale[:, None] * axes * radius_m
    colors = rng.integers(40, 255, (len(d), 3)).astype(np.uint8)
    return TexturedMesh(vertices, np.asarray(sphere.triangles, np.int32), vertex_colors=colors, name="bumpy_blob")


def camera_pose(azimuth_deg: float, elevation_deg: float, distance_m: float,
                target: FloatArray | None = None) -> FloatArray:
    """``T_object_camera`` of a camera on a sphere around the object looking at ``target`` (z up)."""
    a, e = np.deg2rad(azimuth_deg), np.deg2rad(elevation_deg)
    eye = distance_m * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    return look_at(eye, np.zeros(3) if target is None else np.asarray(target, np.float64))


def render_real(mesh: TexturedMesh, T_object_camera: FloatArray,
                intrinsics: CameraIntrinsics = DEFAULT_INTRINSICS, background: int = 40,
                noise: DepthNoiseModel | None = None, seed: int = 0) -> SimKeyframe:
    """A pinhole RGB-D view of the mesh (object frame = mesh frame) with its exact mask.

    Depth is noise-free unless a sensor ``noise`` model is given (seeded).
    """
    T_co = invert(T_object_camera)
    r = render_rgbd({1: mesh}, {1: T_co}, intrinsics, background=(background,) * 3)
    depth = r.depth
    if noise is not None:
        depth = (noise.apply(r.depth, r.labels, np.random.default_rng(seed)) / 1000.0).astype(np.float32)
    return SimKeyframe(r.color, depth, r.labels == 1, intrinsics, np.asarray(T_object_camera, np.float64))


def render_virtual(mesh: TexturedMesh, T_object_camera: FloatArray, extent_m: float = 0.25, size_px: int = 256,
                   certainty: Float32Array | None = None) -> SimKeyframe:
    """An orthographic prior-like view (camera plane z = 0 at ``T_object_camera``); certainty default 1.

    Same projection as ``prior.interface.OrthographicCamera`` (pixel (u, v) sees x = (u - c) s,
    y = (v - c) s with c = (size - 1) / 2, s = extent / size), cast here so that the backend does not
    import the prior package (and torch).
    """
    s, c = extent_m / size_px, (size_px - 1) / 2.0
    T_view_object = np.linalg.inv(T_object_camera)
    verts = (mesh.vertices @ T_view_object[:3, :3].T + T_view_object[:3, 3]).astype(np.float32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(cpu_tensor(verts), cpu_tensor(mesh.triangles.astype(np.uint32)))
    px = (np.arange(size_px, dtype=np.float64) - c) * s
    xx, yy = np.meshgrid(px, px)
    z0 = min(float(verts[:, 2].min()) - 1.0, 0.0)  # start behind everything so no hit is missed
    rays = np.zeros((size_px * size_px, 6), np.float32)
    rays[:, 0], rays[:, 1], rays[:, 2], rays[:, 5] = xx.ravel(), yy.ravel(), z0, 1.0
    hit = scene.cast_rays(cpu_tensor(rays))
    t = hit["t_hit"].numpy()
    valid = np.isfinite(t)
    depth = np.where(valid, t + z0, 0.0).astype(np.float32).reshape(size_px, size_px)
    color = np.zeros((size_px * size_px, 3), np.uint8)
    prim = hit["primitive_ids"].numpy().astype(np.int64)
    color[valid] = mesh.colors_at(prim[valid], hit["primitive_uvs"].numpy()[valid])
    f = 1.0 / s
    intr = CameraIntrinsics(size_px, size_px, f, f, c, c)
    cert = np.ones((size_px, size_px), np.float32) if certainty is None else certainty.astype(np.float32)
    return SimKeyframe(color.reshape(size_px, size_px, 3), depth, valid.reshape(size_px, size_px), intr,
                       np.asarray(T_object_camera, np.float64), certainty=cert, is_virtual=True, orthographic=True)


def virtual_views(mesh: TexturedMesh, distance_m: float = 0.4, extent_m: float = 0.25) -> list[SimKeyframe]:
    """Six prior-like views like Wonder3D's: four around at 0 degrees elevation, plus two diagonal ones."""
    views = [(0.0, 0.0), (90.0, 0.0), (180.0, 0.0), (270.0, 0.0), (45.0, 45.0), (225.0, 45.0)]
    return [render_virtual(mesh, camera_pose(a, e, distance_m), extent_m) for a, e in views]


def perturb_pose(T: FloatArray, trans_m: float, rot_deg: float, rng: np.random.Generator) -> FloatArray:
    """``T`` moved by a random translation of norm ``trans_m`` and a rotation of ``rot_deg``.

    The rotation is about a random axis through the camera centre (applied in the object frame).
    """
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    R = cv2.Rodrigues(axis * np.deg2rad(rot_deg))[0]
    d = rng.normal(size=3)
    d *= trans_m / np.linalg.norm(d)
    out = np.array(T, dtype=np.float64)
    out[:3, :3] = R @ out[:3, :3]
    out[:3, 3] += d
    return out


def orbit_keyframes(mesh: TexturedMesh, n: int, *, turns: float = 1.0,
                    elevation_deg: tuple[float, float] = (25.0, 45.0), distance_m: tuple[float, float] = (0.38, 0.45),
                    start_azimuth_deg: float = 0.0,
                    intrinsics: CameraIntrinsics = DEFAULT_INTRINSICS,
                    noise: DepthNoiseModel | None = None, seed: int = 0) -> list[SimKeyframe]:
    """``n`` real keyframes evenly spaced over ``turns`` orbits; ``noise`` as in :func:`render_real`.

    Elevation and distance wave once per turn, so after a whole turn the camera is back where it started.
    """
    out = []
    for k in range(n):
        s = k / n * turns
        el = elevation_deg[0] + (elevation_deg[1] - elevation_deg[0]) * 0.5 * (1 - np.cos(2 * np.pi * s))
        d = distance_m[0] + (distance_m[1] - distance_m[0]) * 0.5 * (1 - np.cos(2 * np.pi * s))
        out.append(render_real(mesh, camera_pose(start_azimuth_deg + 360.0 * s, el, d), intrinsics,
                               noise=noise, seed=seed + k))
    return out


def random_view_pose(rng: np.random.Generator, distance_m: tuple[float, float] = (0.32, 0.55),
                     elevation_deg: tuple[float, float] = (10.0, 70.0), roll_deg: float = 30.0,
                     offset_m: float = 0.02) -> FloatArray:
    """A random ``T_object_camera`` looking at the object (roll about the optical axis, off-centre aim).

    It is the object seen again after it was moved while hidden.
    """
    T = camera_pose(float(rng.uniform(0, 360)), float(rng.uniform(*elevation_deg)), float(rng.uniform(*distance_m)),
                    target=rng.uniform(-offset_m, offset_m, 3))
    R_roll = cv2.Rodrigues(np.array([0.0, 0.0, np.deg2rad(rng.uniform(-roll_deg, roll_deg))]))[0]
    T[:3, :3] = T[:3, :3] @ R_roll
    return T


def with_pose(kf: SimKeyframe, T_object_camera: FloatArray) -> SimKeyframe:
    """The same images at another (e.g. estimated) pose."""
    return SimKeyframe(kf.color, kf.depth, kf.mask, kf.intrinsics, np.asarray(T_object_camera, np.float64),
                       kf.certainty, kf.is_virtual, kf.orthographic)
