"""Benchmark report: Markdown table in the paper's shape, accuracy curves and pose overlays."""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from unpose_core.geometry.pointcloud import project, transform
from unpose_core.io.bop import BopScene
from unpose_core.sim.mesh import load_mesh

if TYPE_CHECKING:
    from collections.abc import Sequence

    from unpose_core.eval.results import BenchResults, RunResult

METRICS = [("add_auc", "ADD AUC"), ("adds_auc", "ADD-S AUC"), ("recall_add_s_01d", "ADD(-S)<0.1d %"),
           ("chamfer_mm", "Chamfer mm"), ("fscore", "F@5mm"), ("median_ms", "time/frame ms")]
ESTIMATION_NOTE = {
    "per-frame": "per-frame (each test frame from the model alone, no earlier pose)",
    "tracking": "tracking (test frames in time order from their own earlier estimates, started from the model)",
}


@dataclass(frozen=True)
class Spread:
    """Mean and range of one table cell over seeds."""

    mean: float
    low: float
    high: float
    seeds: int
    """How many seeds gave a finite value."""

    @classmethod
    def of(cls, values: Sequence[float]) -> Spread:
        """Of the finite ``values`` (one per seed); all-NaN when none is finite."""
        finite = [v for v in values if np.isfinite(v)]
        if not finite:
            nan = float("nan")
            return cls(nan, nan, nan, 0)
        return cls(float(np.mean(finite)), min(finite), max(finite), len(finite))

    @property
    def width(self) -> float:
        """Range over the seeds, max - min (0 with a single seed)."""
        return self.high - self.low

    def __str__(self) -> str:
        """``53.4`` for one seed, ``53.4 [52.1, 54.0]`` (mean [min, max]) for several."""
        if self.seeds <= 1 or not np.isfinite(self.mean):
            return f"{self.mean:.1f}"
        return f"{self.mean:.1f} [{self.low:.1f}, {self.high:.1f}]"


def _value(run: RunResult, key: str) -> float:
    if key in ("chamfer_mm", "fscore"):
        return float(getattr(run.reconstruction, key))
    return float(getattr(run.summary, key))


def _object_mean(runs: Sequence[RunResult], key: str) -> float:
    vals = [v for v in (_value(r, key) for r in runs) if np.isfinite(v)]
    return float(np.mean(vals)) if vals else float("nan")


def cell(runs: Sequence[RunResult], key: str) -> Spread:
    """``key`` averaged over the objects of each seed, then its mean and range over seeds."""
    by_seed: dict[int, list[RunResult]] = defaultdict(list)
    for r in runs:
        by_seed[r.seed].append(r)
    return Spread.of([_object_mean(rs, key) for _, rs in sorted(by_seed.items())])


def _by_setting(runs: Sequence[RunResult]) -> dict[tuple[str, int], list[RunResult]]:
    out: dict[tuple[str, int], list[RunResult]] = defaultdict(list)
    for r in runs:
        out[(r.setting, r.views)].append(r)
    return dict(sorted(out.items(), key=lambda kv: (kv[0][0] != "known", kv[0][1])))


def markdown_table(results: BenchResults) -> str:
    """Rows method x setting x N x metric; columns the mean over objects, then each object."""
    runs = results.runs
    objects = sorted({(r.scene, r.object_id) for r in runs})
    multi_scene = len({s for s, _ in objects}) > 1 and len({o for _, o in objects}) != len(objects)
    names = [f"{s}/{o}" if multi_scene else str(o) for s, o in objects]
    lines = ["| method | poses | N | metric | mean | " + " | ".join(f"obj {n}" for n in names) + " |",
             "|---|---|---:|---|---:|" + "---:|" * len(names)]
    for (setting, n), group in _by_setting(runs).items():
        for key, label in METRICS:
            per_obj = [cell([r for r in group if (r.scene, r.object_id) == o], key) for o in objects]
            lines.append(f"| {results.method} | {setting} | {n} | {label} | {cell(group, key)} | "
                         + " | ".join(str(c) for c in per_obj) + " |")
    total = sum(len(r.frames) for r in runs)
    lines.append("")
    lines.append(f"{len(runs)} runs, {total} test frames, {results.wall_seconds:.0f} s wall. Estimation "
                 f"{ESTIMATION_NOTE[results.estimation]}. {_seed_note(results.seeds)} AUC over 0-10 cm "
                 f"in 1 mm steps; Chamfer = mean of both directions vs GT surface sampled at "
                 f"{results.gt_surface_density_per_cm2:.0f} pts/cm^2.")
    return "\n".join(lines)


def _seed_note(seeds: Sequence[int]) -> str:
    if len(seeds) <= 1:
        return f"One seed ({', '.join(map(str, seeds))}): no spread measured."
    return f"Seeds {' '.join(map(str, seeds))}: each cell is the mean [min, max] over seeds."


def summary_table(results: BenchResults) -> str:
    """One row per (setting, N) with each metric averaged over objects: the README's table."""
    lines = ["| method | estimation | poses | N | " + " | ".join(label for _, label in METRICS) + " |",
             "|---|---|---|---:|" + "---:|" * len(METRICS)]
    for (setting, n), group in _by_setting(results.runs).items():
        cells = [str(cell(group, key)) for key, _ in METRICS]
        lines.append(f"| {results.method} | {results.estimation} | {setting} | {n} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def reference_table(results: BenchResults) -> str:
    """Per (setting, N): references kept of those offered, and their pose errors (the first is given)."""
    lines = ["| poses | N | kept / offered | ADD mm median | ADD mm p90 | rotation deg median | rotation deg p90 |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for (setting, n), group in _by_setting(results.runs).items():
        if n <= 1:
            continue
        later = [e.errors for r in group for e in r.reference_pose_errors if e.im_id != r.references[0]]
        offered = sum(len(r.references) - 1 for r in group)
        add = [1e3 * e.add for e in later]
        rot = [e.rot_deg for e in later]
        stats = [f"{np.percentile(v, q):.1f}" if v else "-" for v in (add, rot) for q in (50, 90)]
        lines.append(f"| {setting} | {n} | {len(later)} / {offered} | " + " | ".join(stats) + " |")
    return "\n".join(lines)


def symmetry_table(results: BenchResults) -> str:
    """Per object: the ground truth's symmetry, and what was detected on each run's reconstruction."""
    lines = ["| object | ground truth | poses | N | detected (per seed) | axis error deg (max) |",
             "|---|---|---|---:|---|---:|"]
    for (setting, n), group in _by_setting(results.runs).items():
        for obj in sorted({r.object_id for r in group}):
            reps = [r.symmetry for r in group if r.object_id == obj and r.symmetry is not None]
            if not reps:
                continue
            found = ", ".join(f"{x.detected} {x.detected_count}" if x.detected != "none" else "none" for x in reps)
            errors = [x.axis_error_deg for x in reps if np.isfinite(x.axis_error_deg)]
            gt = reps[0]
            truth = "none" if gt.ground_truth == "none" else f"{gt.ground_truth} {gt.ground_truth_count}"
            err = f"{max(errors):.1f}" if errors else "-"
            lines.append(f"| {obj} | {truth} | {setting} | {n} | {found} | {err} |")
    return "\n".join(lines)


def plot_curves(results: BenchResults, path: Path) -> None:
    """Accuracy-vs-threshold curves of ADD and ADD-S, one line per (setting, N), all objects pooled."""
    import matplotlib as mpl  # noqa: PLC0415

    mpl.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    thresholds = np.linspace(0, 0.1, 101)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    pooled: dict[tuple[str, int], dict[str, list[float]]] = defaultdict(lambda: {"add": [], "adds": []})
    for r in results.runs:
        for f in r.frames:
            pooled[(r.setting, r.views)]["add"].append(f.errors.add)
            pooled[(r.setting, r.views)]["adds"].append(f.errors.adds)
    for ax, metric in zip(axes, ("add", "adds"), strict=True):
        for (setting, n), errs in sorted(pooled.items()):
            e = np.asarray(errs[metric])
            ax.plot(thresholds * 100, [(e < t).mean() * 100 for t in thresholds], label=f"{setting} N={n}")
        ax.set_xlabel("threshold (cm)")
        ax.set_title(f"{results.method} ({results.estimation}): {metric.upper().replace('ADDS', 'ADD-S')}")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("accuracy (%)")
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def draw_overlays(results: BenchResults, out: Path, count: int) -> list[Path]:
    """Model points drawn at the estimated (green) and ground-truth (red) pose on a few RGB frames."""
    paths: list[Path] = []
    dataset = Path(results.dataset)
    first_seed = min(results.seeds) if results.seeds else 0
    max_views = max((x.views for x in results.runs), default=0)
    for r in results.runs:
        if count <= 0:
            break
        if r.views != max_views or r.seed != first_seed or not r.frames:
            continue
        scene_dir = next(p for p in [dataset, *dataset.glob("*/*")] if p.name == r.scene and p.is_dir())
        scene = BopScene(scene_dir)
        mesh = load_mesh(scene_dir.parent.parent / "models" / f"obj_{r.object_id:06d}.ply", scale=1e-3)
        pts = mesh.vertices[:: max(1, len(mesh.vertices) // 1500)]
        frame = r.frames[len(r.frames) // 2]
        im_id = frame.im_id
        img = cv2.cvtColor(scene.rgb(im_id), cv2.COLOR_RGB2BGR)
        intr = scene.intrinsics(im_id)
        gt = next(g for g in scene.ground_truth(im_id) if g.object_id == r.object_id).T_camera_object
        for T, colour in ((gt, (0, 0, 255)), (frame.T_camera_object, (0, 255, 0))):
            if T is None:
                continue
            cam = transform(T, pts)
            uv = project(cam[cam[:, 2] > 0.01], intr)
            for u, v in uv.astype(int):
                if 0 <= u < intr.width and 0 <= v < intr.height:
                    cv2.circle(img, (int(u), int(v)), 1, colour, -1)
        label = f"obj {r.object_id} im {im_id} {r.setting} N={r.views} ADD {frame.errors.add * 1000:.1f} mm"
        cv2.putText(img, label, (10, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2)
        path = out / f"overlay_{r.scene}_obj{r.object_id}_{r.setting}_im{im_id}.png"
        cv2.imwrite(str(path), img)
        paths.append(path)
        count -= 1
    return paths


def write_report(results: BenchResults, out: Path, overlays: int = 3) -> str:
    """Write results.md, curves.png and overlays; returns the Markdown table."""
    table = markdown_table(results)
    summary = summary_table(results)
    settings = "".join(f"\n- `{o}`" for o in results.options)
    header = (f"# {results.method} on {results.dataset}\n\nEstimation: {ESTIMATION_NOTE[results.estimation]}. "
              f"{_seed_note(results.seeds)}\n\n" + (f"Overrides:{settings}\n\n" if results.options else ""))
    (out / "results.md").write_text(header + f"## Mean over objects\n\n{summary}\n\n## Per object\n\n{table}\n\n"
                                    f"## Reference poses\n\n{reference_table(results)}\n\n"
                                    f"## Symmetry (detected on the reconstruction)\n\n{symmetry_table(results)}\n")
    plot_curves(results, out / "curves.png")
    draw_overlays(results, out, overlays)
    return table
