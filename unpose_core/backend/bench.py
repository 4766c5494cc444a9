"""``unpose bench-backend``: the backend on procedural synthetic sequences (no data files needed).

Four experiments, each over ``--seeds`` textured boxes:

1. pose graph: keyframes of an orbit (plus the six prior views, fixed) start at poses perturbed by
   ``--perturb-cm`` / ``--perturb-deg``; mean translation / rotation error of the free keyframes before
   and after optimisation, and how far the fixed frames moved (must be 0);
2. loop closure: an orbit of 1.25 turns with a drifting pose estimate, odometry edges to the previous
   keyframe only, loops from retrieval + verification; precision (loop edges whose relative pose is
   right within 1 cm / 2 deg) and recall (keyframes that have a true loop partner, i.e. an earlier
   non-recent keyframe within 30 deg viewing direction, and got a correct loop edge to one);
3. relocalization: a database of two keyframe rings; held-out views from random poses (the object
   moved while hidden: no pose prior); success = within 2 cm / 5 deg; plus views of another object
   (must be rejected);
4. time per new keyframe (decision + insertion with matching and loop search + graph optimisation)
   with 20 and 100 keyframes in the database.

Writes ``bench_backend.json`` and ``bench_backend.md`` to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from unpose_core.backend.icp_edges import IcpEdgeConfig
from unpose_core.backend.rigid import pose_error
from unpose_core.backend.synthetic import (
    SimKeyframe,
    orbit_keyframes,
    perturb_pose,
    random_view_pose,
    render_real,
    textured_box,
    virtual_views,
    with_pose,
)
from unpose_core.backend.system import Backend, BackendConfig
from unpose_core.backend.views import View
from unpose_core.sim.noise import DepthNoiseModel

if TYPE_CHECKING:
    from collections.abc import Sequence

    from unpose_core.backend.pose_graph import Edge
    from unpose_core.interfaces import FloatArray
    from unpose_core.sim.mesh import TexturedMesh

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BackendBenchConfig:
    """One run of the benchmark."""

    seeds: int = 3
    perturb_m: float = 0.02
    perturb_deg: float = 5.0
    graph_keyframes: int = 16
    loop_keyframes: int = 30
    loop_turns: float = 1.25
    reloc_queries: int = 10
    timing_sizes: tuple[int, ...] = (20, 100)
    timing_repeats: int = 3
    threads: int = 0
    """OpenCV threads (0 = OpenCV's default)."""
    depth_noise: bool = False
    """Kinect-like depth noise (``sim.noise.DepthNoiseModel`` defaults) on every real view."""
    icp_edges: bool = False
    """Geometric (ICP) edges as well as feature matches (``IcpEdgeConfig.enabled``)."""
    window_after: int | None = None
    """``BackendConfig.window_after`` (None: its default; 0: every solve over the whole graph)."""

    def backend(self) -> Backend:
        """A backend as this run configures it."""
        c = BackendConfig(icp=IcpEdgeConfig(enabled=self.icp_edges))
        return (c if self.window_after is None else replace(c, window_after=self.window_after)).setup()

    @property
    def noise(self) -> DepthNoiseModel | None:
        """The sensor model of the real views."""
        return DepthNoiseModel() if self.depth_noise else None


def _mean_errors(poses: dict[int, FloatArray], gt: dict[int, FloatArray], ids: Sequence[int]) -> tuple[float, float]:
    e = np.array([pose_error(poses[i], gt[i]) for i in ids]) if ids else np.zeros((1, 2))
    return float(e[:, 0].mean()), float(e[:, 1].mean())


def pose_graph_run(mesh: TexturedMesh, cfg: BackendBenchConfig, seed: int, *, with_prior: bool) -> dict[str, Any]:
    """Experiment 1 on one object."""
    rng = np.random.default_rng(seed)
    be = cfg.backend()
    fixed_before = {}
    if with_prior:
        for kid in be.add_virtual_keyframes(virtual_views(mesh)):
            fixed_before[kid] = be.graph.poses[kid].copy()
    gt: dict[int, FloatArray] = {}
    for k, kf in enumerate(orbit_keyframes(mesh, cfg.graph_keyframes, start_azimuth_deg=rng.uniform(0, 360),
                                                 noise=cfg.noise, seed=seed)):
        est = kf.T_object_camera if k == 0 else perturb_pose(kf.T_object_camera, cfg.perturb_m, cfg.perturb_deg, rng)
        u = be.add_keyframe(with_pose(kf, est))
        gt[u.keyframe_id] = kf.T_object_camera
        if k == 0:
            fixed_before[u.keyframe_id] = est.copy()
    free = [i for i in gt if i not in be.graph.fixed]
    before = _mean_errors(be.graph.poses, gt, free)
    res = be.optimize()
    after = _mean_errors(res.poses, gt, free)
    moved = max(float(np.abs(res.poses[i] - T).max()) for i, T in fixed_before.items())
    return {"seed": seed, "with_prior": with_prior, "free_keyframes": len(free),
            "before_m": before[0], "before_deg": before[1], "after_m": after[0], "after_deg": after[1],
            "fixed_moved_max": moved, "edges": res.num_edges, "residuals": res.num_residuals,
            "loops": sum(e.kind == "loop" for e in be.graph.edges), "iterations": res.iterations,
            "initial_error": res.initial_error, "final_error": res.final_error,
            "initial_rmse_m": res.initial_rmse_m, "final_rmse_m": res.final_rmse_m, "seconds": res.seconds}


def loop_run(mesh: TexturedMesh, cfg: BackendBenchConfig, seed: int) -> dict[str, Any]:
    """Experiment 2 on one object."""
    rng = np.random.default_rng(seed)
    be = cfg.backend()
    kfs = orbit_keyframes(mesh, cfg.loop_keyframes, turns=cfg.loop_turns, start_azimuth_deg=rng.uniform(0, 360),
                          noise=cfg.noise, seed=seed)
    drift = np.eye(4)
    gt: dict[int, FloatArray] = {}
    prev: int | None = None
    order: list[int] = []
    for kf in kfs:
        drift = perturb_pose(np.eye(4), 0.001, 0.3, rng) @ drift  # odometry drift, a random walk
        u = be.add_keyframe(with_pose(kf, drift @ kf.T_object_camera), odometry_to=[] if prev is None else [prev])
        kid = u.keyframe_id
        gt[kid] = kf.T_object_camera
        prev = kid
        order.append(kid)
    excl = be.config.loops.exclude_recent
    dirs = {i: gt[i][:3, 2] for i in gt}
    truth: dict[int, set[int]] = {}
    for a, i in enumerate(order):
        partners = {j for j in order[: max(a - excl, 0)]
                    if np.degrees(np.arccos(np.clip(dirs[i] @ dirs[j], -1, 1))) < 30.0}
        if partners:
            truth[i] = partners
    loops = [e for e in be.graph.edges if e.kind == "loop"]

    def correct(e: Edge) -> bool:
        dt, dr = pose_error(e.T_i_j, np.linalg.inv(gt[e.i]) @ gt[e.j])
        return dt < 0.01 and dr < 2.0

    n_correct = sum(correct(e) for e in loops)
    found = {i for i in truth if any(e.i == i and e.j in truth[i] and correct(e) for e in loops)}
    closing_a = order[round(cfg.loop_keyframes / cfg.loop_turns)] if cfg.loop_turns > 1 else None
    closing = closing_a is not None and any({e.i, e.j} == {closing_a, order[0]} for e in loops)
    free = order[1:]
    before = _mean_errors(be.graph.poses, gt, free)
    res = be.optimize()
    after = _mean_errors(res.poses, gt, free)
    return {"seed": seed, "keyframes": len(order), "loops": len(loops), "correct": n_correct,
            "precision": n_correct / len(loops) if loops else 1.0,
            "queries_with_true_loop": len(truth), "queries_found": len(found),
            "recall": len(found) / len(truth) if truth else 1.0, "closing_edge_found": bool(closing),
            "drift_before_m": before[0], "drift_before_deg": before[1],
            "after_opt_m": after[0], "after_opt_deg": after[1]}


def _reloc_database(mesh: TexturedMesh, noise: DepthNoiseModel | None) -> Backend:
    be = BackendConfig().setup()
    ring = orbit_keyframes(mesh, 12, elevation_deg=(20.0, 20.0), distance_m=(0.4, 0.4), noise=noise)
    ring += orbit_keyframes(mesh, 12, elevation_deg=(55.0, 55.0), distance_m=(0.4, 0.4), start_azimuth_deg=15.0,
                            noise=noise, seed=100)
    for kf in ring:
        be.add_keyframe(kf, detect_loops=False)
    return be


def relocalization_run(mesh: TexturedMesh, other: TexturedMesh, cfg: BackendBenchConfig, seed: int) -> dict[str, Any]:
    """Experiment 3 on one object."""
    rng = np.random.default_rng(1000 + seed)
    be = _reloc_database(mesh, cfg.noise)
    errors, times, ok2, ok1, none = [], [], 0, 0, 0
    for _ in range(cfg.reloc_queries):
        q = render_real(mesh, random_view_pose(rng), noise=cfg.noise, seed=int(rng.integers(1 << 31)))
        t0 = time.perf_counter()
        r = be.relocalize(View.from_keyframe(q))
        times.append(time.perf_counter() - t0)
        if r is None:
            none += 1
            continue
        dt, dr = pose_error(r.T_object_camera, q.T_object_camera)
        errors.append((dt, dr))
        ok2 += int(dt < 0.02 and dr < 5.0)
        ok1 += int(dt < 0.01 and dr < 2.0)
    false_accepts = 0
    for _ in range(cfg.reloc_queries):
        q = render_real(other, random_view_pose(rng), noise=cfg.noise, seed=int(rng.integers(1 << 31)))
        false_accepts += int(be.relocalize(View.from_keyframe(q)) is not None)
    e = np.array(errors) if errors else np.full((1, 2), np.nan)
    n = cfg.reloc_queries
    return {"seed": seed, "queries": n, "success_2cm5deg": ok2 / n, "success_1cm2deg": ok1 / n,
            "returned_none": none / n, "median_m": float(np.median(e[:, 0])), "median_deg": float(np.median(e[:, 1])),
            "other_object_false_accepts": false_accepts / n, "seconds_mean": float(np.mean(times))}


def _rings(mesh: TexturedMesh, n: int, noise: DepthNoiseModel | None) -> list[SimKeyframe]:
    rings = max(1, round(n / 20))
    per = [n // rings + (1 if r < n % rings else 0) for r in range(rings)]
    out: list[SimKeyframe] = []
    for r, m in enumerate(per):
        el = 15.0 + (60.0 * r / max(rings - 1, 1) if rings > 1 else 15.0)
        out += orbit_keyframes(mesh, m, elevation_deg=(el, el), distance_m=(0.35, 0.45), start_azimuth_deg=7.0 * r,
                               noise=noise, seed=1000 * r)
    return out


def timing_run(mesh: TexturedMesh, cfg: BackendBenchConfig, size: int, seed: int) -> dict[str, Any]:
    """Experiment 4: one backend of ``size`` keyframes, then ``timing_repeats`` new keyframes timed."""
    rng = np.random.default_rng(seed)
    be = cfg.backend()
    be.add_virtual_keyframes(virtual_views(mesh))
    for k, kf in enumerate(_rings(mesh, size, cfg.noise)):
        est = kf.T_object_camera if k == 0 else perturb_pose(kf.T_object_camera, 0.005, 1.0, rng)
        be.add_keyframe(with_pose(kf, est))
    be.optimize()
    rows = []
    for _ in range(cfg.timing_repeats):
        kf = render_real(mesh, random_view_pose(rng, roll_deg=0.0), noise=cfg.noise, seed=int(rng.integers(1 << 31)))
        est = perturb_pose(kf.T_object_camera, 0.005, 1.0, rng)
        t0 = time.perf_counter()
        d = be.should_add(View.from_keyframe(kf), est)
        t1 = time.perf_counter()
        u = be.add_keyframe(with_pose(kf, est), d)
        t2 = time.perf_counter()
        res = be.optimize()
        t3 = time.perf_counter()
        rows.append({"decision_s": t1 - t0, "insert_s": t2 - t1, "optimize_s": t3 - t2, "total_s": t3 - t0,
                     "edges_added": len(u.edges) + len(u.loops) + len(u.icp), "graph_edges": res.num_edges,
                     "graph_residuals": res.num_residuals, "iterations": res.iterations})
    return {"keyframes": size, "virtual": 6,
            **{k: float(np.median([r[k] for r in rows])) for k in rows[0]}}


def _agg(rows: list[dict[str, Any]], keys: Sequence[str]) -> dict[str, float]:
    return {k: float(np.mean([r[k] for r in rows])) for k in keys}


def run_bench(cfg: BackendBenchConfig) -> dict[str, Any]:
    """All experiments; returns the JSON-able results."""
    if cfg.threads > 0:
        cv2.setNumThreads(cfg.threads)
    t0 = time.perf_counter()
    meshes = [textured_box(seed=s) for s in range(cfg.seeds)]
    other = textured_box((0.1, 0.1, 0.08), seed=999)
    pg = [pose_graph_run(m, cfg, s, with_prior=p) for s, m in enumerate(meshes) for p in (True, False)]
    log.info("pose graph done (%.0f s)", time.perf_counter() - t0)
    lc = [loop_run(m, cfg, s) for s, m in enumerate(meshes)]
    log.info("loops done (%.0f s)", time.perf_counter() - t0)
    rl = [relocalization_run(m, other, cfg, s) for s, m in enumerate(meshes)]
    log.info("relocalization done (%.0f s)", time.perf_counter() - t0)
    tm = [timing_run(meshes[0], cfg, n, 0) for n in cfg.timing_sizes]
    log.info("timing done (%.0f s)", time.perf_counter() - t0)
    err_keys = ("before_m", "before_deg", "after_m", "after_deg", "fixed_moved_max", "seconds")
    return {
        "config": {k: getattr(cfg, k) for k in cfg.__dataclass_fields__},
        "pose_graph": {"runs": pg,
                       "with_prior": _agg([r for r in pg if r["with_prior"]], err_keys),
                       "without_prior": _agg([r for r in pg if not r["with_prior"]], err_keys)},
        "loops": {"runs": lc, "mean": _agg(lc, ("precision", "recall", "drift_before_m", "drift_before_deg",
                                                "after_opt_m", "after_opt_deg")),
                  "closing_edge_found": sum(r["closing_edge_found"] for r in lc) / len(lc)},
        "relocalization": {"runs": rl, "mean": _agg(rl, ("success_2cm5deg", "success_1cm2deg", "returned_none",
                                                         "median_m", "median_deg", "other_object_false_accepts",
                                                         "seconds_mean"))},
        "timing": tm,
        "seconds": time.perf_counter() - t0,
    }


def _window_after(config: dict[str, Any]) -> int:
    given = config.get("window_after")
    return BackendConfig().window_after if given is None else int(given)


def _markdown(r: dict[str, Any]) -> str:
    pg, lc, rl = r["pose_graph"], r["loops"], r["relocalization"]
    lines = ["# Backend benchmark (synthetic textured boxes)", "",
             (f"Seeds: {r['config']['seeds']}; depth noise: {r['config']['depth_noise']}; "
              f"ICP edges: {r['config'].get('icp_edges', False)}; "
              f"local window above: {_window_after(r['config'])} keyframes (0: never); "
              f"total {r['seconds']:.0f} s."), "",
             "## Pose graph (perturbed keyframes)", "",
             "| setting | before (cm / deg) | after (cm / deg) | fixed frames moved | solve (s) |",
             "|---|---|---|---|---|"]
    for name in ("with_prior", "without_prior"):
        a = pg[name]
        lines.append(f"| {name.replace('_', ' ')} | {100 * a['before_m']:.2f} / {a['before_deg']:.2f} | "
                     f"{100 * a['after_m']:.3f} / {a['after_deg']:.3f} | {a['fixed_moved_max']:.1e} | "
                     f"{a['seconds']:.3f} |")
    m = lc["mean"]
    lines += ["", "## Loop closure (1.25-turn orbit, drifting estimate)", "",
              "| precision | recall | closing edge found | drift before (cm / deg) | after optimisation (cm / deg) |",
              "|---|---|---|---|---|",
              (f"| {m['precision']:.3f} | {m['recall']:.3f} | {lc['closing_edge_found']:.2f} | "
               f"{100 * m['drift_before_m']:.2f} / {m['drift_before_deg']:.2f} | "
               f"{100 * m['after_opt_m']:.2f} / {m['after_opt_deg']:.2f} |")]
    m = rl["mean"]
    lines += ["", "## Relocalization (random held-out poses, no pose prior)", "",
              ("| success 2 cm / 5 deg | success 1 cm / 2 deg | none returned | median error (mm / deg) | "
               "other object accepted | time (s) |"), "|---|---|---|---|---|---|",
              (f"| {m['success_2cm5deg']:.3f} | {m['success_1cm2deg']:.3f} | {m['returned_none']:.3f} | "
               f"{1000 * m['median_m']:.2f} / {m['median_deg']:.3f} | {m['other_object_false_accepts']:.3f} | "
               f"{m['seconds_mean']:.3f} |")]
    lines += ["", "## Time per new keyframe (median)", "",
              "| keyframes (+6 prior) | decision (s) | insert + loops (s) | optimise (s) | total (s) | graph edges |",
              "|---|---|---|---|---|---|"]
    lines += [f"| {t['keyframes']} | {t['decision_s']:.3f} | {t['insert_s']:.3f} | {t['optimize_s']:.3f} | "
              f"{t['total_s']:.3f} | {t['graph_edges']:.0f} |" for t in r["timing"]]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Command line entry point; returns the exit status."""
    d = BackendBenchConfig()
    p = argparse.ArgumentParser(prog="unpose bench-backend", description=(__doc__ or "").split("\n")[0])
    p.add_argument("--out", type=Path, default=None, help="folder for bench_backend.{json,md}")
    p.add_argument("--seeds", type=int, default=d.seeds)
    p.add_argument("--perturb-cm", type=float, default=100 * d.perturb_m)
    p.add_argument("--perturb-deg", type=float, default=d.perturb_deg)
    p.add_argument("--reloc-queries", type=int, default=d.reloc_queries)
    p.add_argument("--timing-sizes", type=int, nargs="+", default=list(d.timing_sizes))
    p.add_argument("--timing-repeats", type=int, default=d.timing_repeats)
    p.add_argument("--threads", type=int, default=d.threads, help="OpenCV threads (0 = default)")
    p.add_argument("--depth-noise", action="store_true", help="Kinect-like depth noise on the real views")
    p.add_argument("--icp-edges", action="store_true", help="geometric (ICP) pose-graph edges as well")
    p.add_argument("--window-after", type=int, default=None,
                   help="solve a local window above this many keyframes (default: the backend's; 0: always full)")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    cfg = BackendBenchConfig(seeds=max(1, a.seeds), perturb_m=a.perturb_cm / 100.0, perturb_deg=a.perturb_deg,
                             reloc_queries=max(1, a.reloc_queries), timing_sizes=tuple(a.timing_sizes),
                             timing_repeats=max(1, a.timing_repeats), threads=a.threads,
                             depth_noise=a.depth_noise, icp_edges=a.icp_edges,
                             window_after=a.window_after)
    result = run_bench(cfg)
    text = json.dumps(result, indent=2)
    if a.out is not None:
        a.out.mkdir(parents=True, exist_ok=True)
        (a.out / "bench_backend.json").write_text(text + "\n")
        (a.out / "bench_backend.md").write_text(_markdown(result))
        log.info("wrote %s", a.out / "bench_backend.md")
    sys.stdout.write(_markdown(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
