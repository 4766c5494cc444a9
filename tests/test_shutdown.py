"""Cooperative cancel: a stopping worker tells its handler, and mapping returns between steps."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

import pytest
import torch
from test_gaussians_mapping import keyframe

from unpose_core.gaussians import MappingConfig
from unpose_ros.nodes.base import UnposeNode

if TYPE_CHECKING:
    from rclpy.context import Context


@pytest.mark.usefixtures("single_torch_thread")
def test_optimize_returns_between_steps_when_asked_and_the_field_stays_usable() -> None:
    mapper = MappingConfig().setup()
    mapper.add_keyframe(keyframe(0, 20))
    mapper.add_keyframe(keyframe(90, 10))
    calls = []

    def stop_after_three() -> bool:
        calls.append(1)
        return len(calls) > 3

    stats = mapper.optimize(50, should_stop=stop_after_three)
    assert stats.stopped and stats.iterations == 3
    assert mapper.field.num > 0 and mapper.field.finite_count() == mapper.field.num
    again = mapper.optimize(4)  # the mapper goes on from a stopped call
    assert not again.stopped and again.iterations == 4
    assert torch.isfinite(torch.tensor(again.last_loss))
    none = mapper.optimize(10, should_stop=lambda: True)
    assert none.stopped and none.iterations == 0


def test_destroying_a_node_cancels_a_busy_worker_cooperatively(context: Context) -> None:
    node = UnposeNode("test_cancel", context=context)
    started, steps = threading.Event(), []

    def long_job(_items: list[int]) -> None:
        started.set()
        for _ in range(600):  # a minute unless cancelled
            if worker.cancel.is_set():
                return
            steps.append(1)
            time.sleep(0.1)

    worker = node.make_worker("long", long_job)
    worker.submit(1)
    assert started.wait(5)
    t0 = time.monotonic()
    node.destroy_node()
    assert time.monotonic() - t0 < 2.0
    assert not worker.alive and not node.workers_alive
    assert len(steps) < 30


def test_a_terminated_replay_stops_the_graph_it_launched(ros_env: dict[str, str], tmp_path: Path) -> None:
    import subprocess  # noqa: PLC0415
    import sys  # noqa: PLC0415

    from conftest import ROOT  # noqa: PLC0415

    proc = subprocess.Popen([sys.executable, "-m", "unpose_ros.cli", "replay", str(ROOT / "bags" / "ycb_table"),
                             "--rate", "1", "--out", str(tmp_path)], env=ros_env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 90
    tracking_log = tmp_path / "logs" / "tracking.log"
    while time.monotonic() < deadline and "ICP kernels" not in (tracking_log.read_text() if tracking_log.exists() else ""):
        time.sleep(0.5)
    assert proc.poll() is None, proc.communicate()
    proc.terminate()  # SIGTERM, as a process manager or `timeout` sends
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130
    assert "Traceback" not in err
    time.sleep(1.0)
    left = [c for c in (_cmdline(p) for p in Path("/proc").iterdir() if p.name.isdigit()) if f"model_dir:={tmp_path}" in c]
    assert not left, f"orphaned nodes: {left}"


def _cmdline(proc_dir: Path) -> str:
    try:
        return (proc_dir / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:  # exited meanwhile
        return ""
