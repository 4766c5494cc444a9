"""The demo scores against the bag's ground-truth models (bags/lmo_scene2/models), symmetry-aware."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import SAMPLE_BAG
from scipy.spatial.transform import Rotation
from unpose_msgs.msg import ObjectState

from unpose_core.eval.bench import load_gt_model
from unpose_core.io.bop import load_models_info
from unpose_ros import demo, replay, replay_scoring

MODELS = SAMPLE_BAG / "models"
NS = 1_000_000_000


def test_the_sample_bag_ships_small_bop_models_of_its_three_objects() -> None:
    infos = load_models_info(MODELS)
    assert sorted(infos) == [1, 10, 11]
    assert sum(p.stat().st_size for p in MODELS.iterdir()) < 1_500_000
    raw = json.loads((MODELS / "models_info.json").read_text())
    assert raw["10"]["diameter"] == pytest.approx(164.62758784)          # BOP's, in mm
    assert len(infos[10].symmetries_discrete) == 1 and len(infos[11].symmetries_discrete) == 1
    for object_id, info in infos.items():
        model = load_gt_model(MODELS, object_id, info)
        assert len(model.points) == 3000                                  # enough vertices for ADD
        extent = model.points.max(axis=0) - model.points.min(axis=0)      # metres, as models_info's size
        np.testing.assert_allclose(extent, info.bbox_size, atol=1.5e-3)


def test_the_demo_bag_is_a_small_30hz_stream_of_three_objects_with_their_models() -> None:
    from unpose_core.io import topics  # noqa: PLC0415
    from unpose_core.io.bags import BagReader  # noqa: PLC0415
    from unpose_core.io.messages import stamp_to_ns  # noqa: PLC0415

    bag = demo.DEFAULT_BAG
    assert sum(p.stat().st_size for p in bag.rglob("*") if p.is_file()) <= 20 * 2**20
    with BagReader(bag) as reader:
        assert {reader.topics[t][1] for t in reader.topics} == {300}
        stamps = [stamp_to_ns(reader.deserialize(m).header.stamp) for m in reader.messages([topics.GROUND_TRUTH])]  # type: ignore[attr-defined]
        ids = {int(o.object_id) for m in reader.messages([topics.GROUND_TRUTH])
               for o in reader.deserialize(m).objects}  # type: ignore[attr-defined]
    assert np.allclose(np.diff(stamps), NS / 30, atol=1)  # 30 Hz, evenly
    assert ids == {2, 14, 15} == set(load_models_info(bag / "models"))


def test_demo_uses_the_bag_models_by_default(tmp_path: Path) -> None:
    assert demo.gt_models(SAMPLE_BAG, None) == MODELS
    assert demo.gt_models(SAMPLE_BAG, tmp_path) == tmp_path
    assert demo.gt_models(SAMPLE_BAG, None, use=False) is None
    assert demo.gt_models(tmp_path, None) is None                         # a bag without models/


def test_demo_passes_the_ground_truth_models_to_the_replay(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    seen: list[replay.ReplayConfig] = []

    def fake_replay(cfg: replay.ReplayConfig) -> dict[str, Any]:
        seen.append(cfg)
        return {"frames_with_output": 1, "exit_codes": {}}

    monkeypatch.setattr(demo, "run_demo", lambda *_: {})
    monkeypatch.setattr(replay, "run_replay", fake_replay)
    monkeypatch.setattr(replay_scoring, "report", lambda _: "")
    assert demo.main(["--bag", str(SAMPLE_BAG), "--out", str(tmp_path), "--max-frames", "2", "--no-video"]) == 0
    assert seen[0].models == MODELS
    assert demo.main(["--bag", str(SAMPLE_BAG), "--out", str(tmp_path), "--no-gt-models", "--no-video"]) == 0
    assert seen[1].models is None
    assert demo.main(["--out", str(tmp_path), "--no-video"]) == 0  # the default bag: the 30 Hz stream, in real time
    assert seen[2].bag == demo.DEFAULT_BAG and seen[2].models == demo.DEFAULT_BAG / "models" and seen[2].rate == 1.0
    assert (seen[0].loops, seen[2].loops) == (1, 3)  # three passes of the demo stream, one of any other bag


def _pose(rotvec: tuple[float, float, float], t: tuple[float, float, float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def test_replay_scores_against_the_bop_models_and_uses_their_symmetries() -> None:
    stamps = [i * NS // 10 for i in range(8)]
    # Ground truth: both objects turn slowly in front of the camera.
    gt = {s: {1: _pose((0.0, 0.1 * i, 0.0), (0.05, 0.0, 0.8)), 11: _pose((0.1 * i, 0.0, 0.0), (-0.05, 0.0, 0.9))}
          for i, s in enumerate(stamps)}
    # The system's object frame is its own (first camera at the object centre): a fixed offset from GT's.
    T_gt_our = _pose((0.3, -0.2, 0.1), (0.01, 0.02, -0.03))
    S = load_models_info(MODELS)[11].symmetries_discrete[0]
    objects: dict[int, dict[int, Any]] = {}
    for i, s in enumerate(stamps):
        lost = i == 5
        ape = (gt[s][1] @ T_gt_our, ObjectState.TRACKING_LOST if lost else ObjectState.TRACKING_OK)
        # From frame 3 on the glue is estimated flipped onto its 180 deg symmetry.
        glue = (gt[s][11] @ (S if i >= 3 else np.eye(4)) @ T_gt_our, ObjectState.TRACKING_OK)
        objects[s] = {1: ape, 11: glue}
    rows = replay_scoring.score_objects(gt, objects, {}, MODELS, stamps)
    ape, glue = rows["1"], rows["11"]
    assert ape["model_points"] == glue["model_points"] == "BOP model (3000)"
    assert ape["symmetry"] == "none" and glue["symmetry"] == "discrete (1)"
    # Ape: exact except the lost frame (inf); 6 scored frames after the first, which fixes the frame.
    assert ape["add_median_mm"] == pytest.approx(0.0, abs=1e-6)
    assert ape["add_auc"] == pytest.approx(ape["add_s_auc"]) == pytest.approx(100.0 * 6 / 7, abs=0.5)
    # Glue: flipped frames are wrong by ADD, right by the symmetry-aware ADD(-S) (and by ADD-S).
    assert glue["add_median_mm"] > 30.0                    # 5 of the 7 scored frames are flipped
    assert glue["add_s_median_mm"] == pytest.approx(0.0, abs=1e-6)
    assert glue["add_s_auc"] == pytest.approx(100.0, abs=0.5)
    assert glue["adds_median_mm"] < 3.0
    table = replay_scoring.report({"end_to_end_latency_ms": {}, "published": 8, "frames": 8, "bag": "x", "rate": 0,
                           "play_seconds": 1.0, "frames_with_output": 8, "objects": rows, "nodes": {}})
    assert "| ADD(-S) AUC |" in table and "| BOP model (3000) | discrete (1) |" in table


def test_the_provisional_models_frame_and_the_real_models_are_each_tied_to_ground_truth() -> None:
    stamps = [i * NS // 10 for i in range(10)]
    gt = {s: {1: _pose((0.0, 0.1 * i, 0.0), (0.05, 0.0, 0.8))} for i, s in enumerate(stamps)}
    # Frames 0-3 against the provisional model (version 0, its own frame), then the real model's frame,
    # 6 cm away; frame 7 is 2 cm off in the real frame.
    T_gt_provisional = _pose((0.3, -0.2, 0.1), (0.01, 0.02, -0.03))
    T_gt_model = _pose((0.3, -0.2, 0.1), (0.01, 0.02, 0.03))
    objects: dict[int, dict[int, Any]] = {}
    for i, s in enumerate(stamps):
        T = gt[s][1] @ (T_gt_provisional if i < 4 else T_gt_model)
        if i == 7:
            T = T.copy()
            T[0, 3] += 0.02
        objects[s] = {1: (T, ObjectState.TRACKING_OK, 0 if i < 4 else 1 + i // 6)}
    row = replay_scoring.score_objects(gt, objects, {}, MODELS, stamps)["1"]
    assert row["provisional_ok"] == 4 and row["ok"] == 10
    assert row["frame_jump_mm"] == pytest.approx(60.0, abs=0.5)
    # 8 scored frames (the two ties are not), all exact but frame 7.
    assert row["add_median_mm"] == pytest.approx(0.0, abs=1e-6)
    assert row["add_auc"] == pytest.approx(100.0 * (7 + 0.8) / 8, abs=1.0)
    # Scored across the jump with one tie, as before, the real model's frames would all be 6 cm off.
    single = {s: {1: (T, st)} for s, ((T, st, _),) in ((s, tuple(o.values())) for s, o in objects.items())}
    old = replay_scoring.score_objects(gt, single, {}, MODELS, stamps)["1"]
    assert old["add_median_mm"] > 50.0
