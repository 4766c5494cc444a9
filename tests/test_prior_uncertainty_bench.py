"""The uncertainty benchmark CLI runs on a tiny setting and writes its JSON and Markdown results."""

from __future__ import annotations

import json

import torch

from unpose_core.prior.bench_uncertainty import main


def test_bench_writes_json_and_markdown(tmp_path, capsys) -> None:
    argv = ["--size", "16", "--width", "16", "--steps", "3", "--samples", "2", "4", "--fit-images", "2",
            "--repeats", "1", "--guidance-scale", "2.0", "--threads", "1", "--out", str(tmp_path)]
    threads = torch.get_num_threads()
    assert main(argv) == 0
    assert torch.get_num_threads() == threads  # restored for the rest of the session
    result = json.loads((tmp_path / "bench_uncertainty.json").read_text())
    assert json.loads(capsys.readouterr().out) == result
    assert [(r["mc_samples"], r["mc_every"]) for r in result["runs"]] == [(2, 1), (2, 5), (4, 1), (4, 5)]
    assert all(r["mc_steps"] >= 1 and r["step_ms"] > 0 for r in result["runs"])
    assert result["plain_step_ms"] > 0
    assert "| S | MC every |" in (tmp_path / "bench_uncertainty.md").read_text()
