"""Synthetic RGB-D sequences of textured meshes on a table, written in the BOP layout.

The output reads with :class:`unpose_core.io.bop.BopScene` exactly like a real BOP test split:
``<out>/models/obj_XXXXXX.ply`` (mm) + ``models_info.json`` and ``<out>/test/<scene>/`` with rgb/,
depth/ (mm), mask/, mask_visib/, scene_camera.json, scene_gt.json, scene_gt_info.json.
"""

from __future__ import annotations

import argparse
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
from tqdm import tqdm

from unpose_core._open3d import o3d
from unpose_core.interfaces import CameraIntrinsics, FloatArray
from unpose_core.sim.mesh import TexturedMesh, load_mesh
from unpose_core.sim.noise import DepthNoiseModel
from unpose_core.sim.render import render_rgbd
from unpose_core.sim.trajectory import orbit_poses

if TYPE_CHECKING:
    from collections.abc import Sequence

log = logging.getLogger(__name__)

D435_640x480 = CameraIntrinsics(640, 480, 615.0, 615.0, 319.5, 239.5, "plumb_bob", (0.0,) * 5)
"""RealSense D435 colour stream at 640x480 (typical factory calibration)."""

YCBV_IDS = {"002": 1, "003": 2, "004": 3, "005": 4, "006": 5, "007": 6, "008": 7, "009": 8, "010": 9, "011": 10,
            "019": 11, "021": 12, "024": 13, "025": 14, "035": 15, "036": 16, "037": 17, "040": 18, "051": 19,
            "052": 20, "061": 21}
"""YCB model number -> BOP YCB-V object id."""


@dataclass(frozen=True)
class SequenceConfig:
    """One synthetic scene: a target object, optionally an occluder, a table and an orbiting camera."""

    target: Path
    """Mesh of the object to track (OBJ with texture or coloured PLY), metres."""
    occluder: Path | None = None
    """A second object placed beside the target, partly hiding it from some views."""
    others: tuple[Path, ...] = ()
    """Further objects set in a row with the target (a multi-object table scene); the camera then looks at
    the middle of the row."""
    n_frames: int = 60
    radius_m: tuple[float, float] = (0.35, 0.8)
    elevation_deg: tuple[float, float] = (15.0, 60.0)
    intrinsics: CameraIntrinsics = D435_640x480
    noise: DepthNoiseModel = field(default_factory=DepthNoiseModel)
    table: bool = True
    seed: int = 0
    scene_id: int = 1
    turns: float = 1.0
    """How far round the camera travels over the sequence (1 = one full circle; 0.2 = a short smooth arc)."""


def object_id_for(path: Path) -> int:
    """BOP YCB-V id from a ``NNN_name`` folder, else a stable id from the name."""
    name = path.parent.name if path.stem == "textured" else path.stem
    return YCBV_IDS.get(name[:3], 100 + sum(map(ord, name)) % 800)


def table_mesh(size_m: float = 1.2, seed: int = 0) -> TexturedMesh:
    """A square table top at z = 0 with a seeded wood-like procedural texture (gives tracking texture)."""
    rng = np.random.default_rng(seed)
    h = 512
    grain = cv2.GaussianBlur(rng.normal(0, 1, (h, h)), (0, 0), sigmaX=40, sigmaY=2)
    speckle = cv2.GaussianBlur(rng.normal(0, 1, (h, h)), (0, 0), 1.5)
    shade = 0.5 + 0.5 * np.tanh(1.5 * grain / grain.std()) * 0.6 + 0.08 * speckle / speckle.std()
    tex = np.stack([150 + 80 * shade, 110 + 60 * shade, 70 + 40 * shade], axis=-1).clip(0, 255).astype(np.uint8)
    s = size_m / 2
    verts = np.array([[-s, -s, 0], [s, -s, 0], [s, s, 0], [-s, s, 0]], dtype=np.float64)
    tris = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 0], [1, 1], [0, 1]], dtype=np.float32).reshape(2, 3, 2)
    return TexturedMesh(verts, tris, uv, tex, None, "table")


def _place_on_table(mesh: TexturedMesh, xy: FloatArray, yaw: float) -> FloatArray:
    """``T_world_object`` putting the mesh's lowest point on z = 0 at ``xy`` with a yaw."""
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    rotated = mesh.vertices @ R.T
    centre = (rotated.max(0) + rotated.min(0)) / 2
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = [xy[0] - centre[0], xy[1] - centre[1], -rotated[:, 2].min()]
    return T


def write_models(meshes: dict[int, TexturedMesh], models_dir: Path) -> None:
    """BOP models: PLY in mm with vertex colours, and models_info.json."""
    models_dir.mkdir(parents=True, exist_ok=True)
    info_path = models_dir / "models_info.json"
    info = json.loads(info_path.read_text()) if info_path.is_file() else {}  # scenes share one models/
    for oid, mesh in meshes.items():
        m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.vertices * 1000.0),
                                      o3d.utility.Vector3iVector(mesh.triangles))
        if mesh.texture is not None and mesh.triangle_uvs is not None:
            # colour of each vertex = texture at the UV of its first corner
            first = np.full(len(mesh.vertices), -1, dtype=np.int64)
            flat = mesh.triangles.reshape(-1)
            first[flat[::-1]] = np.arange(len(flat))[::-1]
            tri, corner = np.divmod(np.maximum(first, 0), 3)
            bary = np.zeros((len(tri), 2), np.float32)
            bary[corner == 1, 0] = 1
            bary[corner == 2, 1] = 1
            colors = mesh.colors_at(tri, bary)
        else:
            colors = mesh.vertex_colors if mesh.vertex_colors is not None else np.full((len(mesh.vertices), 3), 180)
        m.vertex_colors = o3d.utility.Vector3dVector(np.asarray(colors, dtype=np.float64) / 255.0)
        m.compute_vertex_normals()
        o3d.io.write_triangle_mesh(models_dir / f"obj_{oid:06d}.ply", m, write_ascii=False)
        lo, size = mesh.vertices.min(0) * 1000, mesh.extent * 1000
        info[str(oid)] = {"diameter": mesh.diameter * 1000, "min_x": lo[0], "min_y": lo[1], "min_z": lo[2],
                          "size_x": size[0], "size_y": size[1], "size_z": size[2]}
    info_path.write_text(json.dumps(info, indent=1))


def _bbox(mask: np.ndarray) -> list[int]:
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min()), int(ys.max() - ys.min())]


def _layout(cfg: SequenceConfig, rng: np.random.Generator) -> tuple[dict[int, TexturedMesh], dict[int, FloatArray]]:
    """Meshes by object id and their ``T_world_object`` on the table.

    The target at the origin, the others in a row beside it (alternating sides), the occluder at a random
    bearing next to the target.
    """
    meshes = {object_id_for(cfg.target): load_mesh(cfg.target)}
    target_id = next(iter(meshes))
    world: dict[int, FloatArray] = {
        target_id: _place_on_table(meshes[target_id], np.zeros(2), rng.uniform(0, 2 * np.pi)),
    }
    ends = [meshes[target_id].extent[:2].max() / 2] * 2  # how far the row reaches on each side
    for k, path in enumerate(cfg.others):
        oid = object_id_for(path)
        if oid in meshes:
            msg = f"{path} has the object id {oid} of another mesh in the scene"
            raise ValueError(msg)
        meshes[oid] = load_mesh(path)
        side = k % 2
        half = meshes[oid].extent[:2].max() / 2
        x = (ends[side] + 0.04 + half) * (1 if side == 0 else -1)
        ends[side] += 0.04 + 2 * half
        world[oid] = _place_on_table(meshes[oid], np.array([x, rng.uniform(-0.03, 0.03)]), rng.uniform(0, 2 * np.pi))
    if cfg.occluder is not None:
        oid = object_id_for(cfg.occluder)
        meshes[oid] = load_mesh(cfg.occluder)
        gap = 0.5 * (meshes[target_id].extent[:2].max() + meshes[oid].extent[:2].max()) + 0.02
        ang = rng.uniform(0, 2 * np.pi)
        world[oid] = _place_on_table(meshes[oid], gap * np.array([np.cos(ang), np.sin(ang)]), rng.uniform(0, 2 * np.pi))
    return meshes, world


def write_sequence(cfg: SequenceConfig, out: Path, *, progress: bool = True) -> Path:
    """Render the scene and write it under ``out``; returns the scene folder."""
    rng = np.random.default_rng([cfg.seed, cfg.scene_id])
    meshes, world = _layout(cfg, rng)
    target_id = next(iter(meshes))
    write_models(meshes, out / "models")
    scene_dir = out / "test" / f"{cfg.scene_id:06d}"
    for sub in ("rgb", "depth", "mask", "mask_visib"):
        (scene_dir / sub).mkdir(parents=True, exist_ok=True)
    looked_at = [target_id, *(object_id_for(p) for p in cfg.others)]
    target_centre = np.mean([world[i][:3, 3] + np.array([0, 0, meshes[i].extent[2] / 2]) for i in looked_at], axis=0)
    table = table_mesh(seed=cfg.seed)
    cams = orbit_poses(cfg.n_frames, cfg.radius_m, cfg.elevation_deg, seed=cfg.seed * 1000 + cfg.scene_id,
                       target=target_centre, turns=cfg.turns)
    K = cfg.intrinsics.K.reshape(-1).tolist()
    scene_camera, scene_gt, scene_info = {}, {}, {}
    ids = list(meshes)
    for im_id, T_world_camera in enumerate(tqdm(cams, desc=f"render {meshes[target_id].name}", disable=not progress)):
        T_camera_world = np.linalg.inv(T_world_camera)
        poses = {oid: T_camera_world @ world[oid] for oid in ids}
        static = [(table, T_camera_world)] if cfg.table else []
        view = render_rgbd(meshes, poses, cfg.intrinsics, background=(90, 90, 95), static=static)
        depth_mm = cfg.noise.apply(view.depth, view.labels, rng)
        cv2.imwrite(str(scene_dir / "rgb" / f"{im_id:06d}.png"), cv2.cvtColor(view.color, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(scene_dir / "depth" / f"{im_id:06d}.png"), depth_mm)
        scene_camera[str(im_id)] = {"cam_K": K, "depth_scale": 1.0,
                                    "cam_R_w2c": T_camera_world[:3, :3].reshape(-1).tolist(),
                                    "cam_t_w2c": (T_camera_world[:3, 3] * 1000).tolist()}
        gts, infos = [], []
        for gt_idx, oid in enumerate(ids):
            alone = render_rgbd(meshes, {oid: poses[oid]}, cfg.intrinsics).labels == oid
            visib = view.labels == oid
            cv2.imwrite(str(scene_dir / "mask" / f"{im_id:06d}_{gt_idx:06d}.png"), alone.astype(np.uint8) * 255)
            cv2.imwrite(str(scene_dir / "mask_visib" / f"{im_id:06d}_{gt_idx:06d}.png"), visib.astype(np.uint8) * 255)
            gts.append({"cam_R_m2c": poses[oid][:3, :3].reshape(-1).tolist(),
                        "cam_t_m2c": (poses[oid][:3, 3] * 1000).tolist(), "obj_id": oid})
            n_all, n_vis = int(alone.sum()), int(visib.sum())
            infos.append({"bbox_obj": _bbox(alone), "bbox_visib": _bbox(visib), "px_count_all": n_all,
                          "px_count_valid": int((visib & (depth_mm > 0)).sum()), "px_count_visib": n_vis,
                          "visib_fract": n_vis / n_all if n_all else 0.0})
        scene_gt[str(im_id)], scene_info[str(im_id)] = gts, infos
    for name, table_ in (("scene_camera", scene_camera), ("scene_gt", scene_gt), ("scene_gt_info", scene_info)):
        (scene_dir / f"{name}.json").write_text(json.dumps(table_))
    return scene_dir


def main(argv: Sequence[str] | None = None) -> int:
    """``unpose make-synthetic``: write synthetic BOP scenes, one per target mesh."""
    p = argparse.ArgumentParser(prog="unpose make-synthetic", description=__doc__)
    p.add_argument("out", type=Path, help="dataset folder to write (models/ and test/ inside)")
    p.add_argument("meshes", type=Path, nargs="+", help="target meshes (e.g. ycbv_models/*/textured.obj)")
    p.add_argument("--occluder", type=Path, default=None)
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-table", action="store_true")
    p.add_argument("--width", type=int, default=640, help="image width (4:3; intrinsics scale with it)")
    p.add_argument("--height", type=int, default=0,
                   help="image height (0 = 3/4 of the width); the focal length follows the height, so 424x240 "
                        "is the RealSense's 16:9 mode with the same vertical field of view as 640x480")
    p.add_argument("--together", action="store_true",
                   help="one scene with every mesh in a row on the table (default: one scene per mesh)")
    p.add_argument("--turns", type=float, default=1.0, help="how far round the camera goes (1 = a full circle)")
    p.add_argument("--radius", type=float, nargs=2, default=(0.35, 0.8), metavar=("MIN", "MAX"),
                   help="camera distance range, metres")
    p.add_argument("--elevation", type=float, nargs=2, default=(15.0, 60.0), metavar=("MIN", "MAX"),
                   help="camera elevation range, degrees")
    p.add_argument("--noise-correlation-px", type=float, default=0.0,
                   help="spatial correlation of the depth noise (0 = independent per pixel, as fitted on LM-O; "
                        "a stereo camera such as a RealSense correlates over its matching window)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    height = args.height or round(args.width * 3 / 4)
    f = 615.0 * height / 480
    intr = CameraIntrinsics(args.width, height, f, f, (args.width - 1) / 2, (height - 1) / 2)
    common = {"n_frames": args.frames, "intrinsics": intr, "table": not args.no_table, "seed": args.seed,
              "turns": args.turns, "radius_m": tuple(args.radius), "elevation_deg": tuple(args.elevation),
              "noise": DepthNoiseModel(correlation_px=args.noise_correlation_px)}
    if args.together:
        configs = [SequenceConfig(args.meshes[0], args.occluder, others=tuple(args.meshes[1:]), **common)]
    else:  # one dataset, one scene per target; models/ accumulates
        configs = [SequenceConfig(mesh, args.occluder, scene_id=k, **common)
                   for k, mesh in enumerate(args.meshes, start=1)]
    for cfg in configs:
        log.info("wrote %s", write_sequence(cfg, args.out))
    return 0
