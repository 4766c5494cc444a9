"""``unpose replay`` over the sample bag: outputs recorded to a new bag, ADD / ADD-S scored (slow)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import SAMPLE_BAG

from unpose_core.io.bags import BagReader

UNPOSE = [sys.executable, "-m", "unpose_ros.cli"]


@pytest.mark.slow
def test_lockstep_replay_records_outputs_and_scores_every_object(ros_env: dict[str, str], tmp_path: Path) -> None:
    out = subprocess.run([*UNPOSE, "replay", str(SAMPLE_BAG), "--rate", "0", "--max-frames", "25", "--out",
                          str(tmp_path)], capture_output=True, text=True, env=ros_env, check=False, timeout=900)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "Traceback" not in out.stderr
    results = json.loads((tmp_path / "results.json").read_text())
    assert results["published"] == 25 and results["frames_with_output"] == 25 and results["no_output"] == 0
    assert set(results["objects"]) == {"1", "10", "11"}
    assert results["objects"]["11"]["ok"] >= 20 and results["objects"]["11"]["adds_auc"] > 50
    assert all(code == 0 for code in results["exit_codes"].values())
    with BagReader(tmp_path / "bag") as bag:
        recorded = bag.topics
    for topic in ("/unpose/objects", "/tf", "/unpose/gaussian_fields", "/unpose/completed_clouds",
                  "/unpose/keyframe_poses", "/unpose/markers", "/unpose/ground_truth/objects",
                  "/unpose/object_11/pose"):
        assert recorded[topic][1] > 0, topic
    assert recorded["/unpose/objects"][1] == 25


@pytest.mark.slow
def test_real_time_replay_drops_frames_instead_of_queueing_them(ros_env: dict[str, str], tmp_path: Path) -> None:
    out = subprocess.run([*UNPOSE, "replay", str(SAMPLE_BAG), "--rate", "10", "--out", str(tmp_path)],
                         capture_output=True, text=True, env=ros_env, check=False, timeout=900)
    assert out.returncode == 0, out.stdout + out.stderr
    results = json.loads((tmp_path / "results.json").read_text())
    tracking = results["nodes"]["unpose_tracking"]["counters"]
    # 150 frames at 100 Hz (the bag's 10 Hz, ten times as fast) into a tracker slower than 10 ms/frame
    # (three objects, decoding): the latest-only queue drops, counted
    assert tracking["tracking.dropped"] > 0
    assert tracking["tracking.submitted"] == tracking["tracking.dropped"] + results["frames_with_output"] + \
        tracking.get("frames.bad", 0)
    # no backlog: the last frame is answered within a few frames' time of its arrival
    assert results["end_to_end_latency_ms"]["p95"] < 30_000
