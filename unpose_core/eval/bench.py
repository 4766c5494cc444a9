"""``unpose bench``: run a method over the reference-view protocol and score it.

Writes ``results.json`` (per object, N and setting: reference poses, reconstruction scores, per-frame
errors and timings), ``results.md`` (the paper's table shape), accuracy-threshold curves and a few
pose overlays to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from unpose_core.eval import metrics
from unpose_core.eval.methods import check_options, method_registry
from unpose_core.eval.protocol import (
    ObjectSequence,
    Setting,
    noisy_odometry,
    reference_views,
    select_references,
    select_test_frames,
)
from unpose_core.geometry.pointcloud import rotation_angle_deg
from unpose_core.io.bop import BopScene, ModelInfo, load_models_info
from unpose_core.config_overrides import OverrideError
from unpose_core.io.errors import DatasetError
from unpose_core.sim.mesh import TexturedMesh, load_mesh

log = logging.getLogger(__name__)
GT_SURFACE_DENSITY_PER_CM2 = 10.0
"""Ground-truth surface samples for Chamfer / F-score (at least 10k, at most 100k points)."""


@dataclass(frozen=True)
class BenchConfig:
    """One benchmark run."""

    method: str
    dataset: Path
    """BOP split folder holding models/ and test/<scene>/ (or a scene folder itself)."""
    out: Path
    objects: tuple[int, ...] = ()
    """Object ids to evaluate (empty = every annotated object of every scene)."""
    scenes: tuple[str, ...] = ()
    views: tuple[int, ...] = (1, 8, 16)
    settings: tuple[Setting, ...] = ("known", "estimated")
    odometry: bool = True
    """Give noisy camera odometry in setting 'estimated'."""
    test_stride: int = 1
    """Score every k-th test frame (1 = all)."""
    max_test_frames: int = 0
    """Cap on test frames per run (0 = no cap)."""
    seed: int = 0
    overlays: int = 3
    options: tuple[str, ...] = ()
    """``NAME=VALUE`` overrides of the method's configuration (``--set``)."""


@dataclass(frozen=True)
class GroundTruthModel:
    """What scoring needs of one object's model."""

    info: ModelInfo
    points: np.ndarray
    """Model vertices (subsampled) for ADD / ADD-S."""
    tree: cKDTree
    surface: np.ndarray
    """Dense surface samples for Chamfer / F-score."""
    mesh: TexturedMesh


def _scene_dirs(dataset: Path, scenes: Sequence[str]) -> list[Path]:
    if (dataset / "scene_gt.json").is_file():
        return [dataset]
    test = next((dataset / d for d in ("test", "test_all", "val") if (dataset / d).is_dir()), None)
    if test is None:
        msg = f"{dataset} holds neither scene_gt.json nor a test/ folder of scenes"
        raise DatasetError(msg)
    dirs = sorted(p for p in test.iterdir() if (p / "scene_gt.json").is_file())
    return [d for d in dirs if not scenes or d.name in scenes or d.name.lstrip("0") in scenes]


def load_gt_model(models_dir: Path, object_id: int, info: ModelInfo, seed: int = 0) -> GroundTruthModel:
    """Model points and surface samples of one object (BOP PLY, mm -> m)."""
    mesh = load_mesh(models_dir / f"obj_{object_id:06d}.ply", scale=1e-3)
    rng = np.random.default_rng(seed)
    verts = mesh.vertices[rng.choice(len(mesh.vertices), min(len(mesh.vertices), 3000), replace=False)]
    tri = mesh.vertices[mesh.triangles]
    area_cm2 = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum() * 1e4
    n = int(np.clip(area_cm2 * GT_SURFACE_DENSITY_PER_CM2, 10_000, 100_000))
    surface, _ = mesh.sample_surface(n, seed)
    return GroundTruthModel(info, verts, cKDTree(verts), surface, mesh)


def score_frame(T_est: np.ndarray | None, T_gt: np.ndarray, gt: GroundTruthModel) -> dict[str, float]:
    """ADD, ADD-S, symmetry-aware ADD(-S) and rotation/translation errors of one estimate (inf on failure)."""
    if T_est is None or not np.all(np.isfinite(T_est)):
        inf = float("inf")
        return {"add": inf, "adds": inf, "add_s": inf, "trans_mm": inf, "rot_deg": inf}
    add = metrics.add_error(T_est, T_gt, gt.points)
    adds = metrics.adds_error(T_est, T_gt, gt.points, gt.tree)
    if gt.info.symmetries_continuous:
        add_s = adds
    elif gt.info.symmetries_discrete:
        add_s = metrics.add_error_symmetric(T_est, T_gt, gt.points, list(gt.info.symmetries_discrete))
    else:
        add_s = add
    return {"add": add, "adds": adds, "add_s": add_s,
            "trans_mm": float(np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3]) * 1e3),
            "rot_deg": rotation_angle_deg(T_est[:3, :3], T_gt[:3, :3])}


def summarize(frames: list[dict[str, Any]], diameter: float) -> dict[str, float]:
    """AUCs, recall and timing of one run."""
    add = [f["add"] for f in frames]
    adds = [f["adds"] for f in frames]
    secs = [f["seconds"] for f in frames]
    return {"add_auc": metrics.auc(add), "adds_auc": metrics.auc(adds),
            "recall_add_s_01d": metrics.recall_at_diameter([f["add_s"] for f in frames], diameter),
            "frames": len(frames), "failures": sum(1 for a in add if not np.isfinite(a)),
            "median_ms": float(np.median(secs) * 1e3) if secs else float("nan"),
            "p95_ms": float(np.percentile(secs, 95) * 1e3) if secs else float("nan")}


def run_one(cfg: BenchConfig, seq: ObjectSequence, gt: GroundTruthModel, n_views: int, setting: Setting,
            progress: tqdm) -> dict[str, Any]:
    """Reconstruct from N references in one setting, then estimate and score the test frames."""
    method = method_registry()[cfg.method](cfg.seed, cfg.options)
    refs = select_references(seq, n_views)
    odometry = noisy_odometry(seq, cfg.seed) if setting == "estimated" and cfg.odometry else None
    views = reference_views(seq, refs, setting, odometry)
    t0 = time.perf_counter()
    recon = method.reconstruct(views)
    recon_s = time.perf_counter() - t0
    ref_errors = []
    for im_id, T_oc in recon.reference_poses.items():
        T_est = np.linalg.inv(T_oc)
        ref_errors.append({"im_id": im_id, **score_frame(T_est, seq.gt[im_id].T_camera_object, gt)})
    tests = select_test_frames(seq, refs)[:: max(cfg.test_stride, 1)]
    if cfg.max_test_frames > 0:
        tests = tests[: cfg.max_test_frames]
    frames = []
    for im_id in tests:
        obs = seq.observe(im_id)
        t0 = time.perf_counter()
        result = method.estimate(obs)
        dt = time.perf_counter() - t0
        T = result.T_camera_object
        frames.append({"im_id": im_id, "seconds": dt, "visib_fract": seq.gt[im_id].visib_fract,
                       "T_est": None if T is None else np.asarray(T).tolist(), **score_frame(T, seq.gt[im_id].T_camera_object, gt)})
        progress.update(1)
    score = metrics.reconstruction_score(recon.points, gt.surface)
    return {"scene": seq.scene.dir.name, "object_id": seq.object_id, "views": n_views, "setting": setting,
            "references": refs, "reference_pose_errors": ref_errors, "reconstruction": asdict(score),
            "reconstruction_points": len(recon.points), "reconstruction_seconds": recon_s,
            "skipped_no_depth": len(seq.no_depth), "frames": frames, "summary": summarize(frames, gt.info.diameter)}


def run_bench(cfg: BenchConfig) -> dict[str, Any]:
    """Run every (scene, object, N, setting) of ``cfg``; returns the results document."""
    if cfg.method not in method_registry():
        msg = f"unknown method {cfg.method!r}; available: {sorted(method_registry())}"
        raise DatasetError(msg)
    check_options(cfg.method, cfg.options)  # now, not after the data has loaded
    jobs = []
    scene_dirs = _scene_dirs(cfg.dataset, cfg.scenes)
    for scene_dir in scene_dirs:
        scene = BopScene(scene_dir)
        wanted = [o for o in (cfg.objects or scene.object_ids) if o in scene.object_ids]
        if cfg.objects and not wanted and len(scene_dirs) == 1:
            msg = f"objects {list(cfg.objects)} are not annotated in {scene_dir}; present: {scene.object_ids}"
            raise DatasetError(msg)
        models_dir = scene_dir.parent.parent / "models"
        infos = load_models_info(models_dir)
        jobs += [(scene, oid, models_dir, infos[oid]) for oid in wanted]
    if not jobs:
        msg = f"nothing to evaluate in {cfg.dataset} for objects {list(cfg.objects)}"
        raise DatasetError(msg)
    plan = []
    for scene, oid, models_dir, info in jobs:
        seq = ObjectSequence(scene, oid)
        gt = load_gt_model(models_dir, oid, info, cfg.seed)
        for n in cfg.views:
            refs = select_references(seq, n)
            n_tests = len(select_test_frames(seq, refs)[:: max(cfg.test_stride, 1)])
            n_tests = min(n_tests, cfg.max_test_frames) if cfg.max_test_frames > 0 else n_tests
            plan += [(seq, gt, n, s, n_tests) for s in cfg.settings]
    runs = []
    started = time.perf_counter()
    with tqdm(total=sum(p[4] for p in plan), desc=f"bench {cfg.method}", unit="frame") as bar:
        for seq, gt, n, setting, _ in plan:
            bar.set_postfix_str(f"obj {seq.object_id} N={n} {setting}")
            runs.append(run_one(cfg, seq, gt, n, setting, bar))
    return {"method": cfg.method, "dataset": str(cfg.dataset), "options": list(cfg.options), "config": {k: str(v) for k, v in asdict(cfg).items()},
            "gt_surface_density_per_cm2": GT_SURFACE_DENSITY_PER_CM2, "fscore_threshold_mm": 5.0,
            "wall_seconds": time.perf_counter() - started, "runs": runs}


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point."""
    p = argparse.ArgumentParser(prog="unpose bench", description=__doc__)
    p.add_argument("--method", default="baseline", help=f"one of {sorted(method_registry())}")
    p.add_argument("--dataset", type=Path, required=True, help="BOP split (models/ + test/) or one scene folder")
    p.add_argument("--scenes", nargs="*", default=[], help="scene names to use (default: all)")
    p.add_argument("--objects", type=int, nargs="*", default=[])
    p.add_argument("--views", type=int, nargs="+", default=[1, 8, 16])
    p.add_argument("--settings", nargs="+", choices=["known", "estimated"], default=["known", "estimated"])
    p.add_argument("--no-odometry", action="store_true", help="setting 'estimated' without camera odometry")
    p.add_argument("--test-stride", type=int, default=1)
    p.add_argument("--max-test-frames", type=int, default=0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--set", dest="options", action="append", default=[], metavar="NAME=VALUE",
                   help="override a setting of an unpose method, e.g. session.prior=wonder3d "
                        "or session.tracker.registration.scoring.unmeasured_credit=0.5 (repeatable)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    cfg = BenchConfig(args.method, args.dataset, args.out, tuple(args.objects), tuple(args.scenes), tuple(args.views),
                      tuple(args.settings), not args.no_odometry, args.test_stride, args.max_test_frames, args.seed,
                      options=tuple(args.options))
    try:
        results = run_bench(cfg)
    except (DatasetError, OverrideError) as err:
        print(f"unpose bench: {err}")  # noqa: T201
        return 2
    from unpose_core.eval.report import write_report  # noqa: PLC0415 - matplotlib only when reporting

    cfg.out.mkdir(parents=True, exist_ok=True)
    (cfg.out / "results.json").write_text(json.dumps(results, indent=1, allow_nan=True))
    table = write_report(results, cfg.out, overlays=cfg.overlays)
    print(table)  # noqa: T201
    return 0
