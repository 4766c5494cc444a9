"""``unpose bench``: run a method over the reference-view protocol and score it.

Writes ``results.json`` (per object, N, setting and seed: reference poses, reconstruction scores,
per-frame errors and timings; :mod:`unpose_core.eval.results`), ``results.md`` (the paper's table
shape, mean and min-max over seeds), accuracy-threshold curves and a few pose overlays to ``--out``,
and with ``--bop-csv`` the estimates in the BOP challenge format.

``--estimation per-frame`` (default; the BOP / FoundationPose / UnPose-paper protocol) estimates each
test frame from the model alone; ``--estimation tracking`` hands frames over in time order and lets
the method use its own earlier estimates, starting from the model alone.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from unpose_core.config_overrides import OverrideError
from unpose_core.errors import UnposeError
from unpose_core.eval import metrics
from unpose_core.eval.bop_csv import estimates_by_variant, variant_path, write_bop_csv
from unpose_core.eval.methods import MethodFactory, PoseMethod, check_options, method_registry
from unpose_core.eval.protocol import (
    EstimationMode,
    ObjectSequence,
    Setting,
    noisy_odometry,
    reference_views,
    select_references,
    select_test_frames,
)
from unpose_core.eval.results import (
    BenchResults,
    FrameResult,
    PoseErrors,
    ReferencePoseResult,
    RunResult,
    RunSummary,
)
from unpose_core.eval.symmetry_report import symmetry_report
from unpose_core.geometry.pointcloud import rotation_angle_deg
from unpose_core.io.bop import BopScene, ModelInfo, load_models_info
from unpose_core.io.errors import DatasetError
from unpose_core.sim.mesh import TexturedMesh, load_mesh

if TYPE_CHECKING:
    from collections.abc import Sequence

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
    seeds: tuple[int, ...] = (0,)
    """One run per seed (method, odometry noise); the report shows mean and min-max over them."""
    estimation: EstimationMode = "per-frame"
    """Test frames from the model alone (``per-frame``, the headline) or tracked (``tracking``)."""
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


def score_frame(T_est: np.ndarray | None, T_gt: np.ndarray, gt: GroundTruthModel) -> PoseErrors:
    """ADD, ADD-S, symmetry-aware ADD(-S) and rotation/translation errors of one estimate (inf on failure)."""
    if T_est is None or not np.all(np.isfinite(T_est)):
        return PoseErrors.failure()
    add = metrics.add_error(T_est, T_gt, gt.points)
    adds = metrics.adds_error(T_est, T_gt, gt.points, gt.tree)
    if gt.info.symmetries_continuous:
        add_s = adds
    elif gt.info.symmetries_discrete:
        add_s = metrics.add_error_symmetric(T_est, T_gt, gt.points, list(gt.info.symmetries_discrete))
    else:
        add_s = add
    return PoseErrors(add, adds, add_s, float(np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3]) * 1e3),
                      rotation_angle_deg(T_est[:3, :3], T_gt[:3, :3]))


def summarize(frames: Sequence[FrameResult], diameter: float) -> RunSummary:
    """AUCs, recall and timing of one run."""
    add = [f.errors.add for f in frames]
    secs = [f.seconds for f in frames]
    return RunSummary(metrics.auc(add), metrics.auc([f.errors.adds for f in frames]),
                      metrics.recall_at_diameter([f.errors.add_s for f in frames], diameter),
                      len(frames), sum(1 for a in add if not np.isfinite(a)),
                      float(np.median(secs) * 1e3) if secs else float("nan"),
                      float(np.percentile(secs, 95) * 1e3) if secs else float("nan"))


def _matrix(T: np.ndarray | None) -> tuple[tuple[float, ...], ...] | None:
    return None if T is None else tuple(tuple(float(x) for x in row) for row in np.asarray(T))


@dataclass(frozen=True)
class RunSpec:
    """One run of the plan."""

    seq: ObjectSequence
    gt: GroundTruthModel
    views: int
    setting: Setting
    seed: int
    test_frames: int


def run_one(cfg: BenchConfig, spec: RunSpec, progress: tqdm, factory: MethodFactory | None = None) -> RunResult:
    """Reconstruct from N references in one setting, then estimate and score the test frames.

    Test frames go to the method in time order with ``cfg.estimation``; in tracking mode the first
    one carries ``restart=True`` so no pose from the reconstruction (a reference's) is tracked from.
    """
    seq, gt = spec.seq, spec.gt  # noqa: F841
    method = (factory or method_registry()[cfg.method])(spec.seed, cfg.options)
    try:
        return _run_method(cfg, spec, progress, method)
    finally:  # a method that holds processes (the node graph) lets them go
        close = getattr(method, "close", None)
        if callable(close):
            close()


def _run_method(cfg: BenchConfig, spec: RunSpec, progress: tqdm, method: PoseMethod) -> RunResult:
    seq, gt = spec.seq, spec.gt
    refs = select_references(seq, spec.views)
    odometry = noisy_odometry(seq, spec.seed) if spec.setting == "estimated" and cfg.odometry else None
    views = reference_views(seq, refs, spec.setting, odometry)
    t0 = time.perf_counter()
    recon = method.reconstruct(views)
    recon_s = time.perf_counter() - t0
    ref_errors = tuple(ReferencePoseResult(im_id, score_frame(np.linalg.inv(T_oc), seq.gt[im_id].T_camera_object, gt))
                       for im_id, T_oc in recon.reference_poses.items())
    tests = select_test_frames(seq, refs)[:: max(cfg.test_stride, 1)]
    if cfg.max_test_frames > 0:
        tests = tests[: cfg.max_test_frames]
    frames: list[FrameResult] = []
    unreadable: list[int] = []
    for im_id in tests:
        try:
            obs = seq.observe(im_id)
        except DatasetError as err:  # one bad file costs one frame, not the run
            log.warning("test frame %d skipped: %s", im_id, err)
            unreadable.append(im_id)
            progress.update(1)
            continue
        t0 = time.perf_counter()
        result = method.estimate(obs, mode=cfg.estimation, restart=not frames)
        dt = time.perf_counter() - t0
        T = None if result.T_camera_object is None else np.asarray(result.T_camera_object, np.float64)
        errors = score_frame(T, seq.gt[im_id].T_camera_object, gt)
        frames.append(FrameResult(im_id, dt, seq.gt[im_id].visib_fract, errors, _matrix(T), float(result.score)))
        progress.update(1)
    return RunResult(seq.scene.dir.name, seq.object_id, spec.views, spec.setting, cfg.estimation, spec.seed,
                     tuple(refs), ref_errors, metrics.reconstruction_score(recon.points, gt.surface),
                     len(recon.points), recon_s, len(seq.no_depth), tuple(frames),
                     summarize(frames, gt.info.diameter), tuple(unreadable),
                     symmetry_report(recon.points, recon.colors, gt.info))


def _plan(cfg: BenchConfig) -> list[RunSpec]:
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
        gt = load_gt_model(models_dir, oid, info)  # one scoring model for every seed
        for n in cfg.views:
            refs = select_references(seq, n)
            n_tests = len(select_test_frames(seq, refs)[:: max(cfg.test_stride, 1)])
            n_tests = min(n_tests, cfg.max_test_frames) if cfg.max_test_frames > 0 else n_tests
            plan += [RunSpec(seq, gt, n, s, seed, n_tests) for seed in cfg.seeds for s in cfg.settings]
    return plan


def run_bench(cfg: BenchConfig, factory: MethodFactory | None = None) -> BenchResults:
    """Run every (scene, object, N, setting, seed) of ``cfg``; returns the results document.

    ``factory`` replaces the registry's for ``cfg.method`` (``unpose bench --through-graph`` passes one
    that runs every step in the node graph).
    """
    if cfg.method not in method_registry():
        msg = f"unknown method {cfg.method!r}; available: {sorted(method_registry())}"
        raise DatasetError(msg)
    if not cfg.seeds:
        msg = "no seeds to run"
        raise DatasetError(msg)
    check_options(cfg.method, cfg.options)  # now, not after the data has loaded
    plan = _plan(cfg)
    runs = []
    started = time.perf_counter()
    with tqdm(total=sum(p.test_frames for p in plan), desc=f"bench {cfg.method}", unit="frame") as bar:
        for spec in plan:
            bar.set_postfix_str(f"obj {spec.seq.object_id} N={spec.views} {spec.setting} seed {spec.seed}")
            runs.append(run_one(cfg, spec, bar, factory))
    return BenchResults(cfg.method, str(cfg.dataset), cfg.estimation, cfg.seeds, cfg.options,
                        {k: str(v) for k, v in asdict(cfg).items()}, GT_SURFACE_DENSITY_PER_CM2, 5.0,
                        time.perf_counter() - started, tuple(runs))


def main(argv: Sequence[str] | None = None, factory: MethodFactory | None = None) -> int:
    """Command-line entry point (``unpose bench``; with ``--through-graph`` the ROS side passes ``factory``)."""
    p = argparse.ArgumentParser(prog="unpose bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--method", default="baseline", help=f"one of {sorted(method_registry())}")
    p.add_argument("--dataset", type=Path, required=True, help="BOP split (models/ + test/) or one scene folder")
    p.add_argument("--scenes", nargs="*", default=[], help="scene names to use (default: all)")
    p.add_argument("--objects", type=int, nargs="*", default=[])
    p.add_argument("--views", type=int, nargs="+", default=[1, 8, 16])
    p.add_argument("--settings", nargs="+", choices=["known", "estimated"], default=["known", "estimated"])
    p.add_argument("--estimation", choices=["per-frame", "tracking"], default="per-frame",
                   help="per-frame: each test frame from the model alone (the paper's and BOP's protocol); "
                        "tracking: frames in time order, the method may use its own earlier estimates")
    p.add_argument("--no-odometry", action="store_true", help="setting 'estimated' without camera odometry")
    p.add_argument("--test-stride", type=int, default=1)
    p.add_argument("--max-test-frames", type=int, default=0)
    seeds = p.add_mutually_exclusive_group()
    seeds.add_argument("--seeds", type=int, nargs="+", default=None, help="one run per seed (default: 0)")
    seeds.add_argument("--seed", type=int, default=None, help="a single seed (same as --seeds SEED)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--bop-csv", type=Path, default=None, metavar="FILE",
                   help="also write the estimates in the BOP challenge format (one file per setting, N and seed "
                        "when there are several: the variant is joined to the name's method part)")
    p.add_argument("--set", dest="options", action="append", default=[], metavar="NAME=VALUE",
                   help="override a setting of an unpose method, e.g. session.prior=wonder3d "
                        "or session.tracker.registration.scoring.unmeasured_credit=0.5 (repeatable)")
    p.add_argument("--through-graph", action="store_true",
                   help="run every step in the four nodes as separate processes (lockstep), same protocol and "
                        "results schema; per-frame estimation only")
    args = p.parse_args(argv)
    if args.through_graph and factory is None:
        print("unpose bench: --through-graph needs the ROS side: run it as `unpose bench --through-graph ...`")  # noqa: T201
        return 2
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    seed_list = args.seeds if args.seeds is not None else [0 if args.seed is None else args.seed]
    cfg = BenchConfig(args.method, args.dataset, args.out, tuple(args.objects), tuple(args.scenes), tuple(args.views),
                      tuple(args.settings), not args.no_odometry, args.test_stride, args.max_test_frames,
                      tuple(dict.fromkeys(seed_list)), args.estimation, options=tuple(args.options))
    try:
        results = run_bench(cfg, factory)
    except (DatasetError, OverrideError, UnposeError) as err:
        print(f"unpose bench: {err}")  # noqa: T201
        return 2
    from unpose_core.eval.report import write_report  # noqa: PLC0415

    cfg.out.mkdir(parents=True, exist_ok=True)
    (cfg.out / "results.json").write_text(json.dumps(results.to_json(), indent=1, allow_nan=True))
    table = write_report(results, cfg.out, overlays=cfg.overlays)
    if args.bop_csv is not None:
        variants = estimates_by_variant(results)
        for variant, estimates in variants.items():
            path = variant_path(args.bop_csv, variant, only=len(variants) == 1)
            log.info("%d BOP estimates (%s) -> %s", write_bop_csv(path, estimates), variant, path)
    print(table)  # noqa: T201
    return 0
