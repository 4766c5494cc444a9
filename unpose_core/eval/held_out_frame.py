"""One held-out frame of a BOP scene, estimated per frame from an N-view model of the scene's other frames.

``unpose bench-frame`` answers "how does the method do on this (real) frame, with the masks a robot
would have?". For each object: N references are chosen as the benchmark does (:mod:`protocol`), never
the held-out frame itself, the model is built from them at their known poses, and the held-out frame
is estimated from the model alone (global registration, then refinement), once per mask source:

- ``dataset``: the dataset's visible mask (LM-O's are rendered: an unannotated occluder inside the
  object's silhouette is part of it);
- ``segmenter``: the tabletop segmenter's cluster that overlaps that mask most (its IoU is reported).

LM-O scene 2's frame 3 is the one frame of ``../shared/data/lmo_scene2`` with real (Kinect) depth of
the whole scene: table, clutter, an unannotated toy car in front of the eggbox.
Writes ``results.json``, ``results.md`` and one overlay PNG per mask source (estimated outline green
within 10 % of the diameter, red beyond; ground truth white) into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import cv2
import numpy as np

from unpose_core.errors import UnposeError
from unpose_core.eval.bench import load_gt_model, score_frame
from unpose_core.eval.methods import check_options, method_registry
from unpose_core.eval.overlay_video import model_outline
from unpose_core.eval.protocol import ObjectSequence, Observation, reference_views, select_references
from unpose_core.io.bop import BopScene, load_models_info
from unpose_core.io.errors import DatasetError
from unpose_core.segmentation.tabletop import TabletopSegmenter

if TYPE_CHECKING:
    from collections.abc import Mapping, Sequence

    import numpy.typing as npt

    from unpose_core.eval.results import PoseErrors
    from unpose_core.interfaces import CameraIntrinsics, FloatArray, UInt8Array

log = logging.getLogger(__name__)
MaskSource = Literal["dataset", "segmenter"]


@dataclass(frozen=True)
class FrameEstimate:
    """One object's estimate in the held-out frame with one mask source."""

    object_id: int
    mask_source: MaskSource
    visib_fract: float
    """The object's visible share in the frame (dataset annotation)."""
    mask_pixels: int
    mask_iou: float
    """IoU of the mask used with the dataset's visible mask (1 for the dataset's own)."""
    errors: PoseErrors
    diameter_m: float
    seconds: float
    references: tuple[int, ...]
    T_camera_object: tuple[tuple[float, ...], ...] | None

    @property
    def within_tenth_diameter(self) -> bool:
        """ADD(-S) below 10 % of the diameter (the LM-O / BOP recall criterion)."""
        return bool(self.errors.add_s < 0.1 * self.diameter_m)


@dataclass(frozen=True)
class HeldOutConfig:
    """What ``unpose bench-frame`` runs."""

    scene_dir: Path
    frame: int
    objects: tuple[int, ...]
    views: int = 8
    masks: tuple[MaskSource, ...] = ("dataset", "segmenter")
    method: str = "unpose"
    seed: int = 0
    options: tuple[str, ...] = ()


def best_overlap(labels: npt.NDArray[np.uint16], mask: npt.NDArray[np.bool_]) -> tuple[npt.NDArray[np.bool_], float]:
    """The label whose region overlaps ``mask`` with the highest IoU, and that IoU (empty, 0 when none)."""
    ids = np.unique(labels[mask & (labels > 0)])
    best, best_iou = np.zeros_like(mask), 0.0
    for i in ids:
        region = labels == i
        iou = float((region & mask).sum() / (region | mask).sum())
        if iou > best_iou:
            best, best_iou = region, iou
    return best, best_iou


def _masks(cfg: HeldOutConfig, dataset_mask: npt.NDArray[np.bool_],
           labels: npt.NDArray[np.uint16] | None) -> list[tuple[MaskSource, npt.NDArray[np.bool_], float]]:
    out: list[tuple[MaskSource, npt.NDArray[np.bool_], float]] = []
    for source in cfg.masks:
        if source == "dataset":
            out.append((source, dataset_mask, 1.0))
        elif labels is not None:
            region, iou = best_overlap(labels, dataset_mask)
            out.append((source, region, iou))
    return out


def run(cfg: HeldOutConfig) -> list[FrameEstimate]:
    """Build each object's model without the held-out frame, then estimate that frame per mask source."""
    scene = BopScene(cfg.scene_dir)
    if cfg.frame not in scene.image_ids or not scene.has_depth(cfg.frame):
        msg = f"frame {cfg.frame} is not in {cfg.scene_dir} or has no depth"
        raise DatasetError(msg)
    if cfg.method not in method_registry():
        msg = f"unknown method {cfg.method!r}; available: {sorted(method_registry())}"
        raise DatasetError(msg)
    check_options(cfg.method, cfg.options)
    models_dir = cfg.scene_dir.parent.parent / "models"
    infos = load_models_info(models_dir)
    labels = None
    if "segmenter" in cfg.masks:
        labels = TabletopSegmenter().segment(scene.depth(cfg.frame), scene.intrinsics(cfg.frame)).labels
    estimates = []
    for object_id in cfg.objects:
        seq = ObjectSequence(scene, object_id)
        if cfg.frame not in seq.gt:
            msg = f"object {object_id} is not annotated in frame {cfg.frame}"
            raise DatasetError(msg)
        gt = load_gt_model(models_dir, object_id, infos[object_id])
        refs = select_references(seq, cfg.views, exclude={cfg.frame})
        method = method_registry()[cfg.method](cfg.seed, cfg.options)
        method.reconstruct(reference_views(seq, refs, "known"))
        obs = seq.observe(cfg.frame)
        inst = seq.gt[cfg.frame]
        for source, mask, iou in _masks(cfg, np.asarray(obs.mask).astype(bool), labels):
            t0 = time.perf_counter()
            if mask.any():
                result = method.estimate(Observation(cfg.frame, obs.frame, mask.astype(np.uint8)), mode="per-frame")
                T = None if result.T_camera_object is None else np.asarray(result.T_camera_object, np.float64)
            else:  # the segmenter found nothing there
                T = None
            estimates.append(FrameEstimate(
                object_id, source, inst.visib_fract, int(mask.sum()), iou, score_frame(T, inst.T_camera_object, gt),
                gt.info.diameter, time.perf_counter() - t0, tuple(refs),
                None if T is None else tuple(tuple(float(v) for v in row) for row in T)))
            log.info("object %d, %s mask: ADD(-S) %.1f mm", object_id, source, estimates[-1].errors.add_s * 1e3)
    return estimates


def markdown(cfg: HeldOutConfig, estimates: Sequence[FrameEstimate]) -> str:
    """One row per object and mask source."""
    head = (f"Frame {cfg.frame} of {cfg.scene_dir}, per-frame estimation from a {cfg.views}-view model "
            f"(known reference poses, the frame itself never a reference), method {cfg.method}, seed {cfg.seed}.")
    columns = ("| object | visible | mask | mask px | IoU with dataset mask | ADD mm | ADD-S mm | ADD(-S) mm | "
               "10 % of diameter mm | within | s |")
    rows = [head, "", columns, "|---:|---:|---|---:|---:|---:|---:|---:|---:|---|---:|"]
    rows += [f"| {e.object_id} | {e.visib_fract:.0%} | {e.mask_source} | {e.mask_pixels} | {e.mask_iou:.2f} | "
             f"{e.errors.add * 1e3:.1f} | {e.errors.adds * 1e3:.1f} | {e.errors.add_s * 1e3:.1f} | "
             f"{e.diameter_m * 100:.1f} | {'yes' if e.within_tenth_diameter else 'no'} | {e.seconds:.2f} |"
             for e in estimates]
    return "\n".join(rows)


def draw(rgb: UInt8Array, intr: CameraIntrinsics, gt_poses: Mapping[int, FloatArray],
         model_points: Mapping[int, FloatArray], estimates: Sequence[FrameEstimate], source: MaskSource) -> UInt8Array:
    """The frame with each object's ground-truth outline (white) and estimated outline (green / red)."""
    img = np.ascontiguousarray(rgb.copy())
    for e in (e for e in estimates if e.mask_source == source):
        points = model_points[e.object_id]
        cv2.drawContours(img, model_outline(points, gt_poses[e.object_id], intr), -1, (255, 255, 255), 1)
        if e.T_camera_object is not None:
            colour = (40, 220, 40) if e.within_tenth_diameter else (230, 40, 40)
            cv2.drawContours(img, model_outline(points, np.asarray(e.T_camera_object), intr), -1, colour, 2)
    return img


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point (``unpose bench-frame``)."""
    p = argparse.ArgumentParser(prog="unpose bench-frame", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", type=Path, required=True,
                   help="BOP scene folder, e.g. ../shared/data/lmo_scene2/test/000002")
    p.add_argument("--frame", type=int, required=True, help="image id of the held-out frame")
    p.add_argument("--objects", type=int, nargs="+", required=True)
    p.add_argument("--views", type=int, default=8, help="reference views of each model (default 8)")
    p.add_argument("--masks", nargs="+", choices=["dataset", "segmenter"], default=["dataset", "segmenter"])
    p.add_argument("--method", default="unpose")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", dest="options", action="append", default=[], metavar="NAME=VALUE")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    cfg = HeldOutConfig(args.scene, args.frame, tuple(args.objects), args.views, tuple(args.masks), args.method,
                        args.seed, tuple(args.options))
    try:
        estimates = run(cfg)
    except (DatasetError, UnposeError) as err:
        print(f"unpose bench-frame: {err}")  # noqa: T201
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    doc = [{**asdict(e), "within_tenth_diameter": e.within_tenth_diameter} for e in estimates]
    (args.out / "results.json").write_text(json.dumps(doc, indent=1, default=float))
    table = markdown(cfg, estimates)
    (args.out / "results.md").write_text(table + "\n")
    scene = BopScene(cfg.scene_dir)  # the overlays: each model's points loaded once for every mask source
    models_dir = cfg.scene_dir.parent.parent / "models"
    infos = load_models_info(models_dir)
    points = {o: load_gt_model(models_dir, o, infos[o]).points for o in cfg.objects}
    gt_poses = {g.object_id: g.T_camera_object for g in scene.ground_truth(cfg.frame)}
    rgb, intr = scene.rgb(cfg.frame), scene.intrinsics(cfg.frame)
    for source in cfg.masks:
        path = args.out / f"overlay_{source}.png"
        cv2.imwrite(str(path), cv2.cvtColor(draw(rgb, intr, gt_poses, points, estimates, source), cv2.COLOR_RGB2BGR))
    print(table)  # noqa: T201
    return 0
