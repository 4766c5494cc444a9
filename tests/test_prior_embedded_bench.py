"""The prior benchmark's command line on a small vertex-coloured mesh (no shared data needed)."""

from __future__ import annotations

import json
from typing import TYPE_CHECKING

import numpy as np

from unpose_core._open3d import o3d
from unpose_core.prior import bench_prior

if TYPE_CHECKING:
    from pathlib import Path

    import pytest


def test_bench_prior_writes_json_and_markdown(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    box = o3d.geometry.TriangleMesh.create_box(0.1, 0.07, 0.05).subdivide_midpoint(2)
    v = np.asarray(box.vertices)
    box.vertex_colors = o3d.utility.Vector3dVector(0.5 + 0.5 * np.sin(v * 40.0))
    path = tmp_path / "box.ply"
    assert o3d.io.write_triangle_mesh(str(path), box)
    out = tmp_path / "out"
    assert bench_prior.main(["--meshes", str(path), "--views-per-object", "1", "--out", str(out),
                             "--log-level", "WARNING"]) == 0
    doc = json.loads((out / "bench_prior.json").read_text())
    (row, mean) = doc["summary"]
    assert row["object"] == "box"
    assert mean["object"] == "mean"
    assert row["chamfer_completed_mm"] < row["chamfer_observed_mm"]
    assert -1.0 <= row["spearman"] <= 1.0
    assert row["align_ok"] == 1
    assert "| box | 1 |" in (out / "bench_prior.md").read_text()
    assert "Chamfer P0 mm" in capsys.readouterr().out


def test_bench_prior_reports_a_missing_mesh(tmp_path: Path) -> None:
    assert bench_prior.main(["--meshes", str(tmp_path / "nope"), "--models", str(tmp_path),
                             "--log-level", "CRITICAL"]) == 2
