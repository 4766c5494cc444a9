"""``unpose bench-field``: speed of the Gaussian renderer and quality of mapping YCB-V objects.

Writes ``bench_field.json`` (machine-readable) and ``bench_field.md`` (tables) to ``--out`` and prints
the tables. Render timings use a synthetic field (N Gaussians on a sphere whose image spans 80% of the
shorter image side, radii 0.6 x their spacing, opacity 0.8); each case reports the median and the
minimum over ``--repeats`` runs of a forward pass (no gradients, fresh pair list), forward+backward
with a fresh pair list (gradients to all parameters and a pose increment), and forward+backward
reusing the pair list (as mapping and tracking do between rebuilds). Reconstruction: see
:mod:`unpose_core.gaussians.bench_recon`.

CPU threads: with libgomp's default spin-waiting, two threads ran up to 20x slower than one when the
machine's two cores were shared with other processes. ``OMP_WAIT_POLICY`` must be set before torch
loads, so unless it is already set the benchmark re-runs itself in a child process with
``OMP_WAIT_POLICY=PASSIVE``. The load average is recorded next to the timings.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import platform
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from unpose_core.config_overrides import OverrideError, apply_overrides
from unpose_core.gaussians.backend import GaussianTensors
from unpose_core.gaussians.render import render_gaussians
from unpose_core.interfaces import CameraIntrinsics
from unpose_core.sim.noise import DepthNoiseModel

if TYPE_CHECKING:
    from collections.abc import Callable, Sequence

log = logging.getLogger(__name__)

RENDER_CASES = ((128, 128, 5_000), (320, 240, 20_000), (640, 480, 50_000))
"""(width, height, Gaussians) of the timing cases."""
DEFAULT_OBJECTS = ("003_cracker_box", "025_mug", "035_power_drill")
"""Textured YCB-V meshes of the reconstruction benchmark."""


@dataclass(frozen=True)
class RenderTiming:
    """Milliseconds of one render case (median and minimum over the repeats)."""

    width: int
    height: int
    gaussians: int
    pairs: int
    forward_ms: float
    forward_min_ms: float
    forward_backward_ms: float
    forward_backward_min_ms: float
    reuse_forward_backward_ms: float
    reuse_forward_backward_min_ms: float


def sphere_scene(width: int, height: int, n: int, seed: int = 0,
                 ) -> tuple[GaussianTensors, CameraIntrinsics, np.ndarray]:
    """N Gaussians on a sphere of 8 cm radius placed so that its image spans 80% of the shorter side."""
    g = torch.Generator().manual_seed(seed)
    f = 615.0 * width / 640.0
    radius = 0.08
    distance = f * radius / (0.4 * min(width, height))
    p = torch.randn(n, 3, generator=g)
    p = p / p.norm(dim=1, keepdim=True) * radius
    spacing = math.sqrt(4 * math.pi * radius**2 / n)
    gaussians = GaussianTensors(p, torch.full((n,), 0.6 * spacing), torch.rand(n, 3, generator=g),
                                torch.full((n,), 0.8))
    T = np.eye(4)
    T[2, 3] = distance
    return gaussians, CameraIntrinsics(width, height, f, f, (width - 1) / 2, (height - 1) / 2), T


def _time(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    fn()  # warm-up (allocator, lazy initialisation)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3), float(np.min(times) * 1e3)


def time_render(width: int, height: int, n: int, repeats: int) -> RenderTiming:
    """Forward and forward+backward timings of one case."""
    g0, intr, T = sphere_scene(width, height, n)
    params = [t.clone().requires_grad_() for t in (g0.means, g0.radii, g0.colors, g0.opacities)]
    xi = torch.zeros(6, requires_grad=True)

    def forward() -> None:
        with torch.no_grad():
            render_gaussians(GaussianTensors(*params), intr, T)

    first = render_gaussians(GaussianTensors(*params), intr, T)

    def forward_backward(*, reuse: bool) -> None:
        out = render_gaussians(GaussianTensors(*params), intr, T, xi=xi, reuse=first.pairs if reuse else None)
        torch.autograd.backward(out.color.sum() + out.depth.sum() + out.silhouette.sum())

    fwd = _time(forward, repeats)
    fb = _time(lambda: forward_backward(reuse=False), repeats)
    fb_reuse = _time(lambda: forward_backward(reuse=True), repeats)
    pairs = first.pairs.num_pairs if first.pairs is not None else 0
    return RenderTiming(width, height, n, pairs, *fwd, *fb, *fb_reuse)


def _render_table(rows: list[RenderTiming]) -> str:
    lines = ["| image | Gaussians | pairs | forward ms | forward+backward ms | f+b, reused pairs ms |",
             "|---|---|---|---|---|---|"]
    lines += [f"| {r.width}x{r.height} | {r.gaussians} | {r.pairs} "
              f"| {r.forward_ms:.1f} (min {r.forward_min_ms:.1f}) "
              f"| {r.forward_backward_ms:.1f} (min {r.forward_backward_min_ms:.1f}) "
              f"| {r.reuse_forward_backward_ms:.1f} (min {r.reuse_forward_backward_min_ms:.1f}) |" for r in rows]
    return "\n".join(lines)


def _recon_table(rows: list[dict[str, float | int | str]]) -> str:
    lines = [("| object | depth | views | Chamfer mm (acc / comp) | prec / rec @2mm % | prec / rec @5mm % "
              "| PSNR mask dB (warp ref.) | PSNR image dB "
              "| depth L1 mm | coverage | Gaussians | map s |"), "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['object']} | {r['depth_noise']} | {r['views']} | {r['chamfer_mm']:.2f} ({r['accuracy_mm']:.2f} / "
              f"{r['completeness_mm']:.2f}) | {r['precision_2mm']:.1f} / {r['recall_2mm']:.1f} "
              f"| {r['precision_5mm']:.1f} / {r['recall_5mm']:.1f} | {r['psnr_mask_db']:.2f} "
              f"({r['warp_psnr_mask_db']:.2f}) "
              f"| {r['psnr_full_db']:.2f} "
              f"| {r['depth_l1_mm']:.2f} | {r['coverage']:.3f} | {r['gaussians']} | {r['map_seconds']:.1f} |"
              for r in rows]
    return "\n".join(lines)


def _default_models() -> Path:
    shared = os.environ.get("UNPOSE_SHARED_DATA")
    root = Path(shared) if shared else Path(__file__).resolve().parents[3] / "shared" / "data"
    return root / "ycbv_models"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="unpose bench-field", description=(__doc__ or "").split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True, help="folder for bench_field.json and bench_field.md")
    p.add_argument("--models", type=Path, default=None, help="YCB-V models (default ../shared/data/ycbv_models)")
    p.add_argument("--objects", nargs="+", default=list(DEFAULT_OBJECTS), help="model folder names")
    p.add_argument("--views", nargs="+", type=int, default=[1, 8, 16], help="numbers of mapped views")
    p.add_argument("--depth-noise", nargs="+", choices=["clean", "lmo"], default=["clean"],
                   help="depth of the mapped views: exact, and/or with the sensor noise fitted on LM-O's Kinect")
    p.add_argument("--held-out", type=int, default=4, help="held-out views per object")
    p.add_argument("--repeats", type=int, default=7, help="runs per render timing")
    p.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    p.add_argument("--skip-render", action="store_true", help="skip the render timings")
    p.add_argument("--skip-recon", action="store_true", help="skip the reconstruction runs")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", dest="options", action="append", default=[], metavar="NAME=VALUE",
                   help="override the mapping or its schedule, e.g. mapping.surface_points=false, "
                        "schedule.carve_tolerance_m=0, schedule.consistency.remove_hidden=false (repeatable)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark; returns 0 on success, 2 when the models are missing or an override is wrong."""
    args_list = list(sys.argv[1:] if argv is None else argv)
    args = _parser().parse_args(args_list)
    from unpose_core.gaussians.bench_recon import FieldBenchConfig  # noqa: PLC0415

    try:  # before anything slow
        bench_cfg = apply_overrides(FieldBenchConfig(), args.options)
    except OverrideError as err:
        sys.stderr.write(f"unpose bench-field: {err}\n")
        return 2
    if "OMP_WAIT_POLICY" not in os.environ and args.threads > 1:
        env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE"}
        cmd = [sys.executable, "-m", "unpose_core.gaussians.bench", *args_list]
        return subprocess.run(cmd, env=env, check=False).returncode  # noqa: S603
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    report: dict[str, object] = {
        "torch": torch.__version__, "threads": torch.get_num_threads(), "machine": platform.machine(),
        "cpu_count": os.cpu_count(), "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", ""),
        "load_average_before": os.getloadavg(), "options": list(args.options)}
    tables = []
    if not args.skip_render:
        timings = []
        for w, h, n in RENDER_CASES:
            timing = time_render(w, h, n, args.repeats)
            log.info("render %dx%d N=%d: %s", w, h, n, timing)
            timings.append(timing)
        report["render"] = [asdict(t) for t in timings]
        report["load_average_after_render"] = os.getloadavg()
        tables.append(f"## Render (PyTorch backend, CPU, {torch.get_num_threads()} threads)\n\n"
                      + _render_table(timings))
    if not args.skip_recon:
        from unpose_core.gaussians.bench_recon import run_object  # noqa: PLC0415

        models = args.models or _default_models()
        missing = [o for o in args.objects if not (models / o / "textured.obj").is_file()]
        if missing:
            log.error("models not found in %s: %s", models, ", ".join(missing))
            return 2
        rows = []
        for noise_name in args.depth_noise:
            noise = None if noise_name == "clean" else DepthNoiseModel()
            for obj in args.objects:
                rows += [r.as_dict() for r in run_object(models / obj / "textured.obj", args.views,
                                                         held_out=args.held_out, seed=args.seed, noise=noise,
                                                         noise_name=noise_name, cfg=bench_cfg.mapping,
                                                         schedule=bench_cfg.schedule)]
        report["reconstruction"] = rows
        report["load_average_after_recon"] = os.getloadavg()
        tables.append("## Reconstruction (synthetic 320x240 views, known poses; depth of the mapped views clean or "
                      "with LM-O's noise; PSNR and depth on exact held-out views)\n\n" + _recon_table(rows))
    text = "\n\n".join(tables) + "\n"
    (args.out / "bench_field.json").write_text(json.dumps(report, indent=2) + "\n")
    (args.out / "bench_field.md").write_text("# bench-field\n\n" + text)
    sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
