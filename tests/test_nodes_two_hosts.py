"""The graph split across two network namespaces joined by a veth pair (root only; slow)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("ip") is None, reason="needs root and iproute2 (ip netns)")
def test_prior_and_mapping_on_one_host_tracking_on_another(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k != "ROS_AUTOMATIC_DISCOVERY_RANGE"}
    out = subprocess.run([str(ROOT / "scripts" / "two_hosts.sh"), "8", str(tmp_path)], capture_output=True,
                         text=True, timeout=600, env=env, check=False)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    results = json.loads((tmp_path / "replay" / "results.json").read_text())
    recorded = results["recorded"]
    # Host B saw host A's models and keyframe poses, and host A's nodes saw host B's camera.
    assert "/unpose/gaussian_fields" in recorded
    assert "/unpose/keyframe_poses" in recorded
    assert "/unpose_prior/stats" in recorded
    assert sum(o["estimated"] for o in results["objects"].values()) > 0
