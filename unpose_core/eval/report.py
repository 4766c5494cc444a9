"""Benchmark report: Markdown table in the paper's shape, accuracy curves and pose overlays."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from unpose_core.geometry.pointcloud import project, transform
from unpose_core.io.bop import BopScene
from unpose_core.sim.mesh import load_mesh

METRICS = [("add_auc", "ADD AUC"), ("adds_auc", "ADD-S AUC"), ("recall_add_s_01d", "ADD(-S)<0.1d %"),
           ("chamfer_mm", "Chamfer mm"), ("fscore", "F@5mm"), ("median_ms", "time/frame ms")]


def _value(run: dict[str, Any], key: str) -> float:
    if key in ("chamfer_mm", "fscore"):
        return float(run["reconstruction"][key])
    return float(run["summary"][key])


def markdown_table(results: dict[str, Any]) -> str:
    """Rows method x setting x N x metric; columns the mean over objects, then each object."""
    runs = results["runs"]
    objects = sorted({(r["scene"], r["object_id"]) for r in runs})
    multi_scene = len({s for s, _ in objects}) > 1 and len({o for _, o in objects}) != len(objects)
    names = [f"{s}/{o}" if multi_scene else str(o) for s, o in objects]
    by_key: dict[tuple[str, int], dict[tuple[str, int], dict[str, Any]]] = defaultdict(dict)
    for r in runs:
        by_key[(r["setting"], r["views"])][(r["scene"], r["object_id"])] = r
    lines = ["| method | poses | N | metric | mean | " + " | ".join(f"obj {n}" for n in names) + " |",
             "|---|---|---:|---|---:|" + "---:|" * len(names)]
    for (setting, n), per_obj in sorted(by_key.items()):
        for key, label in METRICS:
            vals = [_value(per_obj[o], key) if o in per_obj else float("nan") for o in objects]
            finite = [v for v in vals if np.isfinite(v)]
            mean = float(np.mean(finite)) if finite else float("nan")
            lines.append(f"| {results['method']} | {setting} | {n} | {label} | {mean:.1f} | "
                         + " | ".join(f"{v:.1f}" for v in vals) + " |")
    total = sum(len(r["frames"]) for r in runs)
    lines.append("")
    lines.append(f"{len(runs)} runs, {total} test frames, {results['wall_seconds']:.0f} s wall. AUC over 0-10 cm "
                 f"in 1 mm steps; Chamfer = mean of both directions vs GT surface sampled at "
                 f"{results['gt_surface_density_per_cm2']:.0f} pts/cm^2.")
    return "\n".join(lines)


def summary_table(results: dict[str, Any]) -> str:
    """One row per (setting, N) with each metric averaged over objects: the README's table."""
    by_key: dict[tuple[str, int], list[dict[str, Any]]] = defaultdict(list)
    for r in results["runs"]:
        by_key[(r["setting"], r["views"])].append(r)
    lines = ["| method | poses | N | " + " | ".join(label for _, label in METRICS) + " |",
             "|---|---|---:|" + "---:|" * len(METRICS)]
    for (setting, n), runs in sorted(by_key.items(), key=lambda kv: (kv[0][0] != "known", kv[0][1])):
        cells = []
        for key, _ in METRICS:
            vals = [v for v in (_value(r, key) for r in runs) if np.isfinite(v)]
            cells.append(f"{np.mean(vals):.1f}" if vals else "nan")
        lines.append(f"| {results['method']} | {setting} | {n} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_curves(results: dict[str, Any], path: Path) -> None:
    """Accuracy-vs-threshold curves of ADD and ADD-S, one line per (setting, N), all objects pooled."""
    import matplotlib as mpl  # noqa: PLC0415

    mpl.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    thresholds = np.linspace(0, 0.1, 101)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    pooled: dict[tuple[str, int], dict[str, list[float]]] = defaultdict(lambda: {"add": [], "adds": []})
    for r in results["runs"]:
        for f in r["frames"]:
            pooled[(r["setting"], r["views"])]["add"].append(f["add"])
            pooled[(r["setting"], r["views"])]["adds"].append(f["adds"])
    for ax, metric in zip(axes, ("add", "adds"), strict=True):
        for (setting, n), errs in sorted(pooled.items()):
            e = np.asarray(errs[metric])
            ax.plot(thresholds * 100, [(e < t).mean() * 100 for t in thresholds], label=f"{setting} N={n}")
        ax.set_xlabel("threshold (cm)")
        ax.set_title(f"{results['method']}: {metric.upper().replace('ADDS', 'ADD-S')}")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("accuracy (%)")
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def draw_overlays(results: dict[str, Any], out: Path, count: int) -> list[Path]:
    """Model points drawn at the estimated (green) and ground-truth (red) pose on a few RGB frames."""
    paths: list[Path] = []
    dataset = Path(results["dataset"])
    for r in results["runs"]:
        if count <= 0:
            break
        if r["views"] != max(x["views"] for x in results["runs"]) or not r["frames"]:
            continue
        scene_dir = next(p for p in [dataset, *dataset.glob("*/*")] if p.name == r["scene"] and p.is_dir())
        scene = BopScene(scene_dir)
        mesh = load_mesh(scene_dir.parent.parent / "models" / f"obj_{r['object_id']:06d}.ply", scale=1e-3)
        pts = mesh.vertices[:: max(1, len(mesh.vertices) // 1500)]
        frame = r["frames"][len(r["frames"]) // 2]
        im_id = frame["im_id"]
        img = cv2.cvtColor(scene.rgb(im_id), cv2.COLOR_RGB2BGR)
        intr = scene.intrinsics(im_id)
        gt = next(g for g in scene.ground_truth(im_id) if g.object_id == r["object_id"]).T_camera_object
        for T, colour in ((gt, (0, 0, 255)), (None if frame["T_est"] is None else np.asarray(frame["T_est"]), (0, 255, 0))):
            if T is None:
                continue
            cam = transform(T, pts)
            uv = project(cam[cam[:, 2] > 0.01], intr)
            for u, v in uv.astype(int):
                if 0 <= u < intr.width and 0 <= v < intr.height:
                    cv2.circle(img, (int(u), int(v)), 1, colour, -1)
        label = f"obj {r['object_id']} im {im_id} {r['setting']} N={r['views']} ADD {frame['add'] * 1000:.1f} mm"
        cv2.putText(img, label, (10, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2)
        path = out / f"overlay_{r['scene']}_obj{r['object_id']}_{r['setting']}_im{im_id}.png"
        cv2.imwrite(str(path), img)
        paths.append(path)
        count -= 1
    return paths


def write_report(results: dict[str, Any], out: Path, overlays: int = 3) -> str:
    """Write results.md, curves.png and overlays; returns the Markdown table."""
    table = markdown_table(results)
    summary = summary_table(results)
    options = results.get("options") or []
    settings = "".join(f"\n- `{o}`" for o in options)
    header = f"# {results['method']} on {results['dataset']}\n\n" + (f"Overrides:{settings}\n\n" if options else "")
    (out / "results.md").write_text(header + f"## Mean over objects\n\n{summary}\n\n## Per object\n\n{table}\n")
    plot_curves(results, out / "curves.png")
    draw_overlays(results, out, overlays)
    return table
