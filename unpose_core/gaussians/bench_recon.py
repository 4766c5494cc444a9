"""Reconstruction benchmark: map a YCB-V object from N synthetic RGB-D views with known poses.

Views are ray-cast from the textured mesh (:mod:`unpose_core.sim`) on an orbit around the object
(distance 0.4-0.6 m, elevation 10-60 deg). Colour is rendered at 3x and box-filtered, like a camera
integrating over its pixels (point-sampled texture aliases: 1x vs 4x differ by ~23 dB PSNR on the
cracker box); depth and mask are point samples. Held-out views come from a different orbit and are
never mapped. With ``noise`` (``unpose bench-field --depth-noise lmo``) the mapped views' depth gets the
sensor noise fitted on LM-O's Kinect (:class:`unpose_core.sim.noise.DepthNoiseModel`: sigma = 3.7 mm
at 1 m, growing with z^2, dropout, whole millimetres); held-out views and the ground truth stay exact.

Metrics: Chamfer distance (mean of both directions) and F-score at 5 mm between the centres of the
Gaussians at least 50% opaque and 200k points sampled on the mesh; on held-out views PSNR inside the
object mask and over the whole image (black background), and the L1 error of the silhouette-normalised
rendered depth over the object's pixels.

Reference: ``warp_psnr_mask_db`` is the masked PSNR of image-based rendering from the same training
views, with exact geometry: every held-out object pixel takes the bilinearly sampled colour of the
training view that sees its surface point (depth test) from the direction closest to the held-out
camera; pixels no training view sees are left out (so with few views it scores only the seen part).
It tells how much of the texture the training images sample at all; a field that reaches
it reproduces what the views hold, and beating it by much would need super-resolution.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import torch

from unpose_core.eval.metrics import reconstruction_score
from unpose_core.gaussians.camera import scale_intrinsics
from unpose_core.gaussians.consistency import ConsistencyRule, consistency_pass
from unpose_core.gaussians.keyframe import Keyframe
from unpose_core.gaussians.mapping import MappingConfig
from unpose_core.gaussians.render import render
from unpose_core.interfaces import CameraIntrinsics
from unpose_core.sim.mesh import load_mesh
from unpose_core.sim.render import render_rgbd
from unpose_core.sim.trajectory import orbit_poses

if TYPE_CHECKING:
    from pathlib import Path

    from unpose_core.gaussians.field import GaussianField
    from unpose_core.interfaces import FloatArray
    from unpose_core.sim.mesh import TexturedMesh
    from unpose_core.sim.noise import DepthNoiseModel

log = logging.getLogger(__name__)

CAMERA_320x240 = CameraIntrinsics(320, 240, 307.5, 307.5, 159.5, 119.5)
"""D435-like colour camera (fx = fy = 615 at 640x480) at half resolution."""
SUPERSAMPLING = 3
"""Colour is ray-cast at this many samples per pixel side and averaged."""


@dataclass(frozen=True)
class ReconSchedule:
    """How many mapping iterations a run gets."""

    iterations_per_view: int = 12
    """Adam steps after each added keyframe (over all keyframes so far)."""
    final_iterations_per_view: int = 16
    """Steps of the final pass over all keyframes, per keyframe."""
    min_final_iterations: int = 60
    """At least this many final steps (matters for 1 view)."""
    final_lr_scale: float = 0.1
    """The final pass anneals the learning rates from 1 to this factor (cracker box, 16 views:
    25.3 -> 26.4 dB held-out masked PSNR at the same 448 steps as 20 per view + 8 per view at full rate)."""
    consistency: ConsistencyRule = field(default_factory=ConsistencyRule)
    """Hidden-inside removal, as the mapping stage applies it."""
    carve_tolerance_m: float = 0.005
    """Free-space carving by every view (the session's ``carve_tolerance_m``); 0 = none."""


@dataclass(frozen=True)
class FieldBenchConfig:
    """What ``unpose bench-field --set NAME=VALUE`` overrides: the mapping and its schedule."""

    mapping: MappingConfig = field(default_factory=MappingConfig)
    schedule: ReconSchedule = field(default_factory=ReconSchedule)


@dataclass(frozen=True)
class View:
    """One synthetic RGB-D view."""

    color: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    T_object_camera: FloatArray


@dataclass(frozen=True)
class ReconResult:
    """Scores of one (object, number of views) run."""

    object: str
    views: int
    depth_noise: str
    """``clean`` or the noise preset of the mapped views' depth."""
    chamfer_mm: float
    accuracy_mm: float
    completeness_mm: float
    fscore_5mm: float
    precision_2mm: float
    """Share of the model's points within 2 mm of the ground-truth surface."""
    recall_2mm: float
    precision_5mm: float
    recall_5mm: float
    psnr_mask_db: float
    psnr_full_db: float
    depth_l1_mm: float
    warp_psnr_mask_db: float
    """Masked PSNR of the nearest-view warp reference (see the module docstring)."""
    coverage: float
    """Fraction of held-out object pixels with rendered silhouette > 0.5."""
    gaussians: int
    map_seconds: float

    def as_dict(self) -> dict[str, float | int | str]:
        """JSON-ready fields."""
        return asdict(self)


def synth_view(mesh: TexturedMesh, T_object_camera: FloatArray, intr: CameraIntrinsics,
               noise: DepthNoiseModel | None = None, rng: np.random.Generator | None = None) -> View:
    """Ray-cast one view: supersampled colour, point-sampled depth (``noise`` added) and mask."""
    T_camera_object: FloatArray = np.asarray(np.linalg.inv(T_object_camera), dtype=np.float64)
    point = render_rgbd({1: mesh}, {1: T_camera_object}, intr)
    fine = render_rgbd({1: mesh}, {1: T_camera_object}, scale_intrinsics(intr, SUPERSAMPLING))
    s, h, w = SUPERSAMPLING, intr.height, intr.width
    color = fine.color.astype(np.float64).reshape(h, s, w, s, 3).mean(axis=(1, 3))
    depth = point.depth
    if noise is not None:
        depth = noise.apply(depth, point.labels, rng or np.random.default_rng(0)).astype(np.float32) / 1000.0
    return View(np.round(color).astype(np.uint8), depth, point.labels == 1, T_object_camera)


def orbit(mesh: TexturedMesh, n: int, seed: int) -> list[FloatArray]:
    """``n`` camera poses ``T_object_camera`` around the mesh's bounding-box centre."""
    centre = 0.5 * (mesh.vertices.max(axis=0) + mesh.vertices.min(axis=0))
    return orbit_poses(n, radius_m=(0.4, 0.6), elevation_deg=(10.0, 60.0), seed=seed, target=centre)


def held_out_scores(field: GaussianField, views: list[View], intr: CameraIntrinsics,
                    cfg: MappingConfig) -> tuple[float, float, float, float]:
    """Mean masked PSNR, full-image PSNR, depth L1 (m) and coverage over held-out views."""
    psnr_mask, psnr_full, depth_l1, coverage = [], [], [], []
    with torch.no_grad():
        for v in views:
            out = render(field, intr, np.linalg.inv(v.T_object_camera), settings=cfg.render)
            err2 = ((out.color.clamp(0, 1).cpu().numpy() - v.color / 255.0) ** 2).mean(axis=-1)
            psnr_mask.append(-10 * np.log10(max(float(err2[v.mask].mean()), 1e-12)))
            psnr_full.append(-10 * np.log10(max(float(err2.mean()), 1e-12)))
            valid = v.mask & (v.depth > 0)
            depth = out.normalized_depth().cpu().numpy()
            depth_l1.append(float(np.abs(depth - v.depth)[valid].mean()))
            coverage.append(float((out.silhouette.cpu().numpy()[valid] > 0.5).mean()))
    return (float(np.mean(psnr_mask)), float(np.mean(psnr_full)), float(np.mean(depth_l1)),
            float(np.mean(coverage)))


def warp_reference_psnr(train: list[View], tests: list[View], intr: CameraIntrinsics, centre: FloatArray,
                        depth_tolerance_m: float = 0.003) -> float:
    """Mean masked PSNR of warping the best-placed visible training view into each held-out view."""
    psnrs = []
    for v in tests:
        ys, xs = np.nonzero(v.mask & (v.depth > 0))
        z = v.depth[ys, xs].astype(np.float64)
        p_cam = np.stack([(xs - intr.cx) / intr.fx * z, (ys - intr.cy) / intr.fy * z, z], axis=1)
        p_obj = p_cam @ v.T_object_camera[:3, :3].T + v.T_object_camera[:3, 3]
        view_dir = _unit(v.T_object_camera[:3, 3] - centre)
        best = np.full(len(z), -np.inf)
        color = np.zeros((len(z), 3))
        for t in train:
            T_ct = np.linalg.inv(t.T_object_camera)
            q = p_obj @ T_ct[:3, :3].T + T_ct[:3, 3]
            u, w = q[:, 0] / q[:, 2] * intr.fx + intr.cx, q[:, 1] / q[:, 2] * intr.fy + intr.cy
            ui, wi = np.rint(u).astype(int), np.rint(w).astype(int)
            inside = (q[:, 2] > 0) & (ui >= 0) & (ui < intr.width) & (wi >= 0) & (wi < intr.height)
            seen = np.zeros(len(z))
            seen[inside] = t.depth[wi[inside], ui[inside]]
            closeness = float(_unit(t.T_object_camera[:3, 3] - centre) @ view_dir)
            use = inside & (np.abs(seen - q[:, 2]) < depth_tolerance_m) & (closeness > best)
            if use.any():
                color[use] = _bilinear(t.color, u[use], w[use])
                best[use] = closeness
        found = np.isfinite(best)
        err2 = ((color[found] - v.color[ys, xs][found]) / 255.0) ** 2
        psnrs.append(-10 * np.log10(max(float(err2.mean()), 1e-12)) if found.any() else 0.0)
    return float(np.mean(psnrs))


def _unit(x: FloatArray) -> FloatArray:
    return np.asarray(x / np.linalg.norm(x), dtype=np.float64)


def _bilinear(image: np.ndarray, u: FloatArray, v: FloatArray) -> FloatArray:
    """(N, 3) colours of ``image`` at sub-pixel (u, v), edges clamped."""
    h, w = image.shape[:2]
    u, v = np.clip(u, 0, w - 1), np.clip(v, 0, h - 1)
    u0, v0 = np.minimum(np.floor(u).astype(int), w - 2), np.minimum(np.floor(v).astype(int), h - 2)
    fu, fv = (u - u0)[:, None], (v - v0)[:, None]
    img = image.astype(np.float64)
    top = img[v0, u0] * (1 - fu) + img[v0, u0 + 1] * fu
    bottom = img[v0 + 1, u0] * (1 - fu) + img[v0 + 1, u0 + 1] * fu
    return np.asarray(top * (1 - fv) + bottom * fv, dtype=np.float64)


def reconstruct(train: list[View], intr: CameraIntrinsics, cfg: MappingConfig,
                schedule: ReconSchedule) -> tuple[GaussianField, float]:
    """Map the views in order, with the session's consistency pass around every optimisation.

    Returns the field and the mapping wall time (s).
    """
    t0 = time.perf_counter()
    mapper = cfg.setup()
    for v in train:
        mapper.add_keyframe(Keyframe(v.color, v.depth, v.mask, intr, v.T_object_camera))
        consistency_pass(mapper, schedule.consistency, schedule.carve_tolerance_m)
        mapper.optimize(schedule.iterations_per_view)
    final = max(schedule.final_iterations_per_view * len(train), schedule.min_final_iterations)
    consistency_pass(mapper, schedule.consistency, schedule.carve_tolerance_m)
    stats = mapper.optimize(final, final_lr_scale=schedule.final_lr_scale)
    consistency_pass(mapper, schedule.consistency, schedule.carve_tolerance_m)
    log.info("mapped %d views: %d Gaussians, final loss %.4f -> %.4f", len(train), stats.num_gaussians,
             stats.first_loss, stats.last_loss)
    return mapper.field, time.perf_counter() - t0


def run_object(mesh_path: Path, view_counts: list[int], *, held_out: int = 4, seed: int = 0,
               intr: CameraIntrinsics = CAMERA_320x240, cfg: MappingConfig | None = None,
               schedule: ReconSchedule | None = None, noise: DepthNoiseModel | None = None,
               noise_name: str = "lmo") -> list[ReconResult]:
    """All view counts for one mesh (views of a smaller count are a prefix of the larger orbit's views).

    ``noise`` is added to the mapped views' depth (seeded by ``seed``); ``noise_name`` labels the rows.
    """
    cfg, schedule = cfg or MappingConfig(), schedule or ReconSchedule()
    mesh = load_mesh(mesh_path)
    name = mesh.name
    gt_points, _ = mesh.sample_surface(200_000, seed=seed)
    tests = [synth_view(mesh, T, intr) for T in orbit(mesh, held_out, seed + 1000)]
    results = []
    for n in view_counts:
        rng = np.random.default_rng(seed + 7)
        train = [synth_view(mesh, T, intr, noise, rng) for T in orbit(mesh, n, seed)]
        field, seconds = reconstruct(train, intr, cfg, schedule)
        points, _ = field.point_cloud(0.5)
        score = reconstruction_score(points, gt_points, threshold_m=0.005)
        fine = reconstruction_score(points, gt_points, threshold_m=0.002)
        psnr_mask, psnr_full, depth_l1, coverage = held_out_scores(field, tests, intr, cfg)
        centre = 0.5 * (mesh.vertices.max(axis=0) + mesh.vertices.min(axis=0))
        warp = warp_reference_psnr(train, tests, intr, centre)
        result = ReconResult(name, n, "clean" if noise is None else noise_name, score.chamfer_mm, score.accuracy_mm,
                             score.completeness_mm, score.fscore, fine.precision, fine.recall, score.precision,
                             score.recall, psnr_mask, psnr_full, depth_l1 * 1e3, warp, coverage, field.num, seconds)
        log.info("%s", result)
        results.append(result)
    return results
