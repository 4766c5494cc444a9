"""What ``unpose replay`` prints: per-object ADD / ADD-S against the bag's ground truth, per-node stats.

The estimated object frame is the first camera's at the object centre, not the GT model's, so it is
tied to the GT once, at the first good estimate (as the benchmark's reference-view protocol does).
Only TRACKING_OK poses count; a frame without one scores as an infinite error.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from unpose_msgs.msg import ObjectState

from unpose_core.eval import metrics

if TYPE_CHECKING:
    from pathlib import Path


def report(results: dict[str, Any]) -> str:
    """Markdown tables: per-object accuracy and per-node timings."""
    e2e = results["end_to_end_latency_ms"]
    latency = f"p50 {e2e['p50']:.0f} ms, p95 {e2e['p95']:.0f} ms" if e2e else "n/a"
    gt = sum(r["gt_frames"] for r in results["objects"].values())
    ok = sum(r["ok"] for r in results["objects"].values())
    tracked = f"; TRACKING_OK in {ok} of {gt} object-frames ({100 * ok / gt:.0f} %)" if gt else ""
    lines = [f"replayed {results['published']} of {results['frames']} frames of {results['bag']} at rate "  # noqa: ISC004
             f"{results['rate']} in {results['play_seconds']:.1f} s; {results['frames_with_output']} ObjectArrays; "
             f"end-to-end latency {latency}{tracked}", ""]
    rows = ["| object | GT frames | estimated | tracked ok (provisional) | frame jump mm | ADD AUC | ADD-S AUC | "  # noqa: ISC004
            "ADD(-S) AUC | ADD med mm | "
            "ADD-S med mm | ADD(-S) med mm | last pose (x y z m) | model points | symmetry |",
            "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---|---|"]
    for object_id, r in sorted(results["objects"].items(), key=lambda kv: int(kv[0])):
        pose = " ".join(f"{v:.3f}" for v in r["last_position"]) if r["last_position"] else "-"
        jump = f"{r['frame_jump_mm']:.0f}" if "frame_jump_mm" in r else "-"
        rows.append(f"| {object_id} | {r['gt_frames']} | {r['estimated']} | {r['ok']} ({r.get('provisional_ok', 0)}) | "
                    f"{jump} | {r['add_auc']:.1f} | "
                    f"{r['adds_auc']:.1f} | {r.get('add_s_auc', float('nan')):.1f} | {r['add_median_mm']:.1f} | "
                    f"{r['adds_median_mm']:.1f} | {r.get('add_s_median_mm', float('nan')):.1f} | {pose} | "
                    f"{r['model_points']} | {r.get('symmetry', 'n/a')} |")
    note = ("(provisional: OK frames against the first view's surface, model version 0; frame jump: how far the "
            "published object frame moved when the first real model came; each frame is tied to GT at its own "
            "first good estimate)")
    return "\n".join([*lines, *rows, note, "", stats_table(results["nodes"])])


def score_objects(gt: dict[int, dict[int, np.ndarray]], objects: dict[int, dict[int, Any]],
                  clouds: dict[int, np.ndarray], models: Path | None, stamps: list[int]) -> dict[str, Any]:
    """ADD / ADD-S per GT object over the replayed frames (only TRACKING_OK poses count; others = inf).

    ``objects``: stamp -> object id -> (``T_camera_object``, tracking state[, model version]). The
    system's object frame is its own, so it is tied to the GT model's at the first good estimate; a
    provisional model (version 0) has a frame of its own that the first real model replaces (a
    documented jump of the published frame, "What a grasp planner reads"), so each of the two is tied
    at its own first good estimate. A tie frame is not scored.
    """
    out: dict[str, Any] = {}
    ids = sorted({i for s in stamps for i in gt.get(s, {})})
    infos = {}
    if models is not None:
        from unpose_core.io.bop import load_models_info  # noqa: PLC0415

        infos = load_models_info(models)
    for object_id in ids:
        gt_stamps = [s for s in stamps if object_id in gt.get(s, {})]
        est = {s: objects[s][object_id] for s in gt_stamps if object_id in objects.get(s, {})
               and objects[s][object_id] != -1}
        ok = [s for s in gt_stamps if s in est and est[s][1] == ObjectState.TRACKING_OK]
        row: dict[str, Any] = {"gt_frames": len(gt_stamps), "estimated": len(est), "ok": len(ok),
                               "add_auc": float("nan"), "adds_auc": float("nan"), "add_median_mm": float("nan"),
                               "adds_median_mm": float("nan"), "add_s_auc": float("nan"),
                               "add_s_median_mm": float("nan"), "symmetry": "n/a", "model_points": "none",
                               "last_position": None}
        out[str(object_id)] = row
        if not ok:
            continue
        row["last_position"] = [float(v) for v in est[ok[-1]][0][:3, 3]]
        first = _frame_ties(ok, est, gt, object_id)
        ties = {frame: T for frame, (_, T) in first.items()}
        tie_stamps = {s for s, _ in first.values()}  # not scored: each is exact by construction
        T_our_gt = ties[_frame_of(est[ok[0]])]
        row["provisional_ok"] = sum(1 for s in ok if _frame_of(est[s]) == "provisional")
        if len(ties) == 2:  # how far the published frame moved when the first real model came
            jump = np.linalg.inv(ties["provisional"]) @ ties["model"]
            row["frame_jump_mm"] = float(np.linalg.norm(jump[:3, 3]) * 1e3)
        gt_model = None
        if models is not None and object_id in infos:
            from unpose_core.eval.bench import load_gt_model  # noqa: PLC0415

            gt_model = load_gt_model(models, object_id, infos[object_id])
            points = gt_model.points
            row["model_points"] = f"BOP model ({len(points)})"
            row["symmetry"] = _symmetry_name(infos[object_id])
        elif object_id in clouds and len(clouds[object_id]):
            cloud = clouds[object_id]
            T_gt_our = np.linalg.inv(ties.get("model", T_our_gt))  # the cloud is the real model's
            points = cloud @ T_gt_our[:3, :3].T + T_gt_our[:3, 3]
            row["model_points"] = f"reconstruction ({len(points)})"
        else:
            continue
        ok_set = set(ok)
        errors = [_frame_errors(est[s][0] @ ties[_frame_of(est[s])] if s in ok_set else None, gt[s][object_id],
                                points, gt_model)
                  for s in gt_stamps[gt_stamps.index(ok[0]):] if s not in tie_stamps]
        if errors:
            add, adds, add_s = (np.array(column) for column in zip(*errors, strict=True))
            row.update(add_auc=metrics.auc(add), adds_auc=metrics.auc(adds),
                       add_median_mm=float(np.median(add) * 1e3), adds_median_mm=float(np.median(adds) * 1e3))
            if gt_model is not None:
                row.update(add_s_auc=metrics.auc(add_s), add_s_median_mm=float(np.median(add_s) * 1e3))
    return out


def _frame_of(estimate: tuple[Any, ...]) -> str:
    """Which object frame an estimate is in: the provisional model's or the real model's."""
    from unpose_core.pipeline.provisional import PROVISIONAL_VERSION  # noqa: PLC0415 (torch: only when scoring)

    return "provisional" if len(estimate) > 2 and estimate[2] == PROVISIONAL_VERSION else "model"


def _frame_ties(ok: list[int], est: dict[int, Any], gt: dict[int, dict[int, np.ndarray]],
                object_id: int) -> dict[str, tuple[int, np.ndarray]]:
    """Object frame -> (stamp, ``T_our_gt``) of the first good estimate in that frame."""
    ties: dict[str, tuple[int, np.ndarray]] = {}
    for s in ok:
        frame = _frame_of(est[s])
        if frame not in ties:
            ties[frame] = (s, np.linalg.inv(est[s][0]) @ gt[s][object_id])
    return ties


def _frame_errors(T_est: np.ndarray | None, T_gt: np.ndarray, points: np.ndarray,
                  gt_model: Any) -> tuple[float, float, float]:  # noqa: ANN401
    """ADD, ADD-S and the symmetry-aware ADD(-S) of one frame, metres (inf without an estimate).

    With a GT model they are the benchmark's scorer's (``eval.bench.score_frame``: ADD(-S) uses the
    models_info symmetries); against the reconstruction ADD(-S) is not scored (it repeats ADD-S).
    """
    if gt_model is not None:
        from unpose_core.eval.bench import score_frame  # noqa: PLC0415

        e = score_frame(T_est, T_gt, gt_model)
        return e.add, e.adds, e.add_s
    if T_est is None:
        return float("inf"), float("inf"), float("inf")
    adds = metrics.adds_error(T_est, T_gt, points)
    return metrics.add_error(T_est, T_gt, points), adds, adds


def _symmetry_name(info: Any) -> str:  # noqa: ANN401
    """How the symmetry-aware ADD(-S) treats an object.

    ``none`` (= ADD), ``discrete (n)`` (smallest ADD over the identity and the n symmetries) or
    ``continuous`` (= ADD-S).
    """
    if info.symmetries_continuous:
        return "continuous"
    if info.symmetries_discrete:
        return f"discrete ({len(info.symmetries_discrete)})"
    return "none"


def stats_table(nodes: dict[str, dict[str, Any]]) -> str:
    """Per node: main timings, drops, errors, peak RSS (from their last ~/stats)."""
    rows = ["| node | timings ms (p50 / p95, n) | dropped | errors / bad input | peak RSS MB |",
            "|---|---|---|---|---:|"]
    for name, snap in sorted(nodes.items()):
        timings = ", ".join(f"{k} {v['p50']:.0f} / {v['p95']:.0f} ({v['n']})" for k, v in snap["timings_ms"].items())
        counters = snap["counters"]
        dropped = {k: v for k, v in counters.items() if ("dropped" in k or "overflow" in k) and v}
        bad = {k: v for k, v in counters.items() if ("error" in k or "bad" in k or "failed" in k) and v}
        rows.append(f"| {name} | {timings or '-'} | {dropped or 0} | {bad or 0} | {snap['peak_rss_mb']:.0f} |")
    return "\n".join(rows)
