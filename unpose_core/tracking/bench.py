"""``unpose bench-tracking``: latency and accuracy of the session on smooth synthetic sequences.

Per YCB-V object: a 640x480 camera circles the object on a textured table (a quarter turn over
``--frames`` frames, distance and elevation varying, depth with the LM-O-fitted sensor noise). The
session initialises from frame 0 (prior -> alignment -> field -> mapping) with the mesh's frame as
the object frame, then tracks every later frame, adding keyframes as new sides come into view.
Reported: time to the first model (prior, alignment, the first mapping pass: when the graph can publish
a first pose), initialisation time (prior, alignment, mapping), per-frame tracking time (median, p95) of
frames that tracked without re-registration, the time of a forced global registration, and the
share of frames within 5 mm / 5 deg and the mean ADD of the tracked poses.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from unpose_core.config_overrides import OverrideError, apply_overrides
from unpose_core.eval.metrics import add_error
from unpose_core.geometry.pointcloud import invert, rotation_angle_deg
from unpose_core.interfaces import CameraIntrinsics, RgbdFrame
from unpose_core.session import SessionConfig
from unpose_core.sim.mesh import TexturedMesh, load_mesh
from unpose_core.sim.noise import DepthNoiseModel
from unpose_core.sim.render import render_rgbd
from unpose_core.sim.sequence import table_mesh
from unpose_core.sim.trajectory import orbit_poses
from unpose_core.tracking.errors import TrackingError
from unpose_core.tracking.refine import RenderRefineConfig

log = logging.getLogger(__name__)

CAMERA_640x480 = CameraIntrinsics(640, 480, 615.0, 615.0, 319.5, 239.5)
DEFAULT_OBJECTS = ("003_cracker_box", "025_mug", "035_power_drill")


@dataclass(frozen=True)
class FrameRecord:
    """One tracked frame."""

    index: int
    seconds: float
    registered: bool
    state: int
    trans_mm: float
    rot_deg: float
    add_mm: float


def sequence(mesh: TexturedMesh, frames: int, seed: int) -> list[tuple[RgbdFrame, np.ndarray, np.ndarray]]:
    """(frame, mask, T_camera_object) of a quarter orbit around the object standing on a table."""
    T_world_object = np.eye(4)
    T_world_object[2, 3] = -mesh.vertices[:, 2].min()  # base on the table (z = 0)
    target = T_world_object[:3, 3] + np.array([0.0, 0.0, 0.5 * mesh.extent[2]])
    table = table_mesh(seed=seed)
    noise = DepthNoiseModel()
    rng = np.random.default_rng(seed)
    out = []
    for T_world_camera in orbit_poses(frames, radius_m=(0.45, 0.6), elevation_deg=(25.0, 45.0), seed=seed,
                                      target=target, turns=0.25):
        T_camera_world = invert(T_world_camera)
        T_co = T_camera_world @ T_world_object
        r = render_rgbd({1: mesh}, {1: T_co}, CAMERA_640x480, static=[(table, T_camera_world)])
        depth = noise.apply(r.depth, r.labels, rng).astype(np.float32) / 1000.0
        out.append((RgbdFrame(0, "camera", r.color, depth, CAMERA_640x480), r.labels == 1, T_co))
    return out


def run_object(path: Path, cfg: SessionConfig, frames: int, seed: int) -> dict[str, Any]:
    """Initialise on frame 0, track the rest; timings and errors."""
    mesh = load_mesh(path)
    seq = sequence(mesh, frames, seed)
    gt_points = mesh.sample_surface(2000, seed)[0]
    session = cfg.setup()
    frame0, mask0, T0 = seq[0]
    report = session.initialize(frame0, mask0, np.linalg.inv(T0))
    if not report.ok:
        return {"object": path.parent.name, "error": report.reason}
    records = []
    for k, (frame, mask, T) in enumerate(seq[1:], start=1):
        r = session.track(frame, mask)
        if r.T_camera_object is None:
            records.append(FrameRecord(k, r.seconds, r.registered, int(r.state), np.inf, np.inf, np.inf))
            continue
        records.append(FrameRecord(k, r.seconds, r.registered, int(r.state),
                                   float(np.linalg.norm(r.T_camera_object[:3, 3] - T[:3, 3]) * 1e3),
                                   rotation_angle_deg(r.T_camera_object[:3, :3], T[:3, :3]),
                                   add_error(r.T_camera_object, T, gt_points) * 1e3))
    if session.tracker is None:
        msg = "the session has no tracker after initialize()"
        raise TrackingError(msg)
    reg_times = []
    for frame, mask, _ in seq[1::max(1, len(seq) // 4)][:4]:
        t0 = time.perf_counter()
        session.tracker.register(frame, mask)
        reg_times.append(time.perf_counter() - t0)
    tracked = [r.seconds for r in records if not r.registered]
    good = [r for r in records if r.trans_mm < 5.0 and r.rot_deg < 5.0]
    return {
        "object": path.parent.name,
        "init_s": report.seconds, "init_prior_s": report.seconds_prior,
        "init_alignment_s": report.seconds_alignment, "init_mapping_s": report.seconds_mapping,
        "first_model_s": report.seconds_to_first_model,
        "track_median_ms": float(np.median(tracked) * 1e3) if tracked else float("nan"),
        "track_p95_ms": float(np.percentile(tracked, 95) * 1e3) if tracked else float("nan"),
        "registration_median_s": float(np.median(reg_times)),
        "registration_p95_s": float(np.percentile(reg_times, 95)),
        "within_5mm_5deg": len(good) / max(len(records), 1),
        "mean_add_mm": float(np.mean([min(r.add_mm, 100.0) for r in records])),
        "re_registrations": sum(r.registered for r in records),
        "keyframes": len(session.real_keyframes),
        "frames": [asdict(r) for r in records],
    }


def markdown(results: list[dict[str, Any]]) -> str:
    """Human-readable table."""
    lines = [("| object | first model s | init s (prior/align/map) | track ms median / p95 | registration s | "
              "<5mm,5deg | mean ADD mm | re-reg | keyframes |"), "|---|---:|---|---|---|---:|---:|---:|---:|"]
    for r in results:
        if "error" in r:
            lines.append(f"| {r['object']} | failed: {r['error']} | | | | | | | |")
            continue
        lines.append(f"| {r['object']} | {r['first_model_s']:.1f} | {r['init_s']:.1f} ({r['init_prior_s']:.1f}/"
                     f"{r['init_alignment_s']:.1f}/{r['init_mapping_s']:.1f}) | "
                     f"{r['track_median_ms']:.0f} / {r['track_p95_ms']:.0f} | "
                     f"{r['registration_median_s']:.2f} | {100 * r['within_5mm_5deg']:.0f}% | {r['mean_add_mm']:.1f} | "
                     f"{r['re_registrations']} | {r['keyframes']} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """CLI entry point."""
    p = argparse.ArgumentParser(prog="unpose bench-tracking", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models", type=Path, default=Path("../shared/data/ycbv_models"),
                   help="folder of YCB-V model folders (each with textured.obj)")
    p.add_argument("--objects", nargs="*", default=list(DEFAULT_OBJECTS))
    p.add_argument("--frames", type=int, default=40)
    p.add_argument("--render-refine", action="store_true", help="add render-and-compare after ICP")
    p.add_argument("--prior", choices=["embedded", "wonder3d", "none"], default="embedded",
                   help="wonder3d needs --set wonder3d.checkpoint=DIR --set wonder3d.laplace_path=FILE")
    p.add_argument("--set", dest="options", action="append", default=[], metavar="NAME=VALUE",
                   help="override a SessionConfig setting, e.g. tracker.min_inlier_ratio=0.5 (repeatable)")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0 = default)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        cfg = apply_overrides(SessionConfig(prior=args.prior, seed=args.seed), args.options)
    except OverrideError as err:
        log.error("%s", err)  # noqa: TRY400
        return 2
    if args.render_refine:
        cfg = replace(cfg, tracker=replace(cfg.tracker, render_refine=RenderRefineConfig()))
    results = []
    for name in args.objects:
        path = args.models / name / "textured.obj"
        if not path.is_file():
            log.error("no mesh at %s", path)
            return 2
        results.append(run_object(path, cfg, args.frames, args.seed))
        print(markdown(results[-1:]).splitlines()[-1], flush=True)  # noqa: T201
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps({"config": {"frames": args.frames, "prior": args.prior,
                                                                  "render_refine": args.render_refine,
                                                                  "options": args.options},
                                                       "objects": results}, indent=1))
    md = markdown(results)
    (args.out / "results.md").write_text(md)
    print(md)  # noqa: T201
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
