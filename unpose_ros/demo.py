"""``unpose demo``: a bundled bag through the UnPose node graph, as on a robot.

The default bag (``bags/ycb_table``) is a 10 s, 30 Hz camera stream of three YCB objects on a table,
replayed in real time (``--rate 1``); ``--bag bags/lmo_scene2 --rate 0`` is the real-image check
(LM-O, a sparse sample of a video, so every frame is a global registration).

1. Transport check: ``unpose play`` publishes the bag and ``unpose monitor`` (another process)
   decodes every message and prints a table per topic; nothing may be lost or undecodable.
2. The graph: the four nodes (prior, mapping, tracking, backend) start as separate processes and the
   bag is replayed into them (``unpose replay``: lockstep with ``--rate 0``, else timed); the demo prints
   per-object poses, ADD / ADD-S / symmetry-aware ADD(-S) against the bag's ground-truth poses and
   models (``<bag>/models``, BOP layout: the bundled bag ships decimated LM-O models), and per-node
   timings, drops and memory. ``--timeout`` bounds the whole run: frames not replayed by then are
   skipped (and counted).
3. Pictures: ``overlay.mp4`` and ``contact_sheet.png`` in ``--out``: every frame with each object's
   model outline and axes at the estimated pose, coloured by tracking state.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING

from unpose_core.io.bags import BagReader

if TYPE_CHECKING:
    from collections.abc import Sequence

DEFAULT_BAG = Path(__file__).resolve().parents[1] / "bags" / "ycb_table"


def gt_models(bag: Path, models: Path | None, *, use: bool = True) -> Path | None:
    """The BOP models folder to score against.

    ``models`` if given, else ``<bag>/models`` if it holds a models_info.json; None (score against the
    reconstruction) when ``use`` is False or there is none.
    """
    if not use:
        return None
    if models is not None:
        return models
    default = bag / "models"
    return default if (default / "models_info.json").is_file() else None


def ros_env() -> dict[str, str]:
    """Environment for child processes: localhost-only discovery unless the user chose otherwise."""
    env = dict(os.environ)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    return env


def run_demo(bag: Path, rate: float, timeout_s: float) -> dict[str, dict[str, object]]:
    """Play ``bag`` into a monitor process; returns the monitor's per-topic report."""
    with BagReader(bag) as reader:
        topics = {t: typ for t, (typ, _) in reader.topics.items()}
        expected = {t: n for t, (_, n) in reader.topics.items()}
    with tempfile.TemporaryDirectory(prefix="unpose_demo_") as tmp:
        report, ready = Path(tmp) / "report.json", Path(tmp) / "ready"
        py = [sys.executable, "-m", "unpose_ros.cli"]
        monitor = subprocess.Popen([*py, "monitor", *(f"{t}:{typ}" for t, typ in topics.items()),  # noqa: S603
                                    "--idle-timeout", "3", "--max-wait", str(timeout_s),
                                    "--json", str(report), "--ready-file", str(ready)], env=ros_env())
        try:
            deadline = time.monotonic() + 30
            while not ready.exists() and monitor.poll() is None and time.monotonic() < deadline:
                time.sleep(0.05)
            subprocess.run([*py, "play", str(bag), "--rate", str(rate)], env=ros_env(), check=True,  # noqa: S603
                           timeout=timeout_s)
            monitor.wait(timeout=timeout_s)
        finally:
            if monitor.poll() is None:
                monitor.terminate()
                monitor.wait(timeout=10)
        result: dict[str, dict[str, object]] = json.loads(report.read_text())
    for topic, rep in result.items():
        rep["expected"] = expected[topic]
    return result


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point; exit 1 if any input was lost or undecodable, or the graph failed."""
    p = argparse.ArgumentParser(prog="unpose demo", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bag", type=Path, default=DEFAULT_BAG)
    p.add_argument("--rate", type=float, default=1.0,
                   help="playback speed (1 = real time, as a camera; 0 = lockstep, as fast as the graph keeps up)")
    p.add_argument("--timeout", type=float, default=600.0, help="seconds for the whole demo")
    p.add_argument("--out", type=Path, default=None, help="keep the recording, models and logs here")
    p.add_argument("--skip-graph", action="store_true", help="only the transport check")
    p.add_argument("--max-frames", type=int, default=0,
                   help="frames replayed through the graph (0 = all; for bags/lmo_scene2 at --rate 0 about 3 s per "
                        "frame with three objects on a 2-core CPU)")
    p.add_argument("--loops", type=int, default=0,
                   help="play the frames this many times (the camera jumps back to the start between passes); "
                        "0 = 3 for the default bag (the first models take most of one 10 s pass on a 2-core CPU), "
                        "else 1")
    p.add_argument("--no-video", action="store_true", help="skip the overlay video and contact sheet")
    p.add_argument("--models", type=Path, default=None,
                   help="BOP models folder for ADD / ADD-S (default: <bag>/models when it has models_info.json)")
    p.add_argument("--no-gt-models", action="store_true",
                   help="score against the method's own reconstruction instead of ground-truth models")
    args = p.parse_args(argv)
    models = gt_models(args.bag, args.models, use=not args.no_gt_models)
    args.loops = args.loops or (3 if args.bag == DEFAULT_BAG else 1)
    t0 = time.monotonic()
    result = run_demo(args.bag, args.rate, args.timeout)
    bad = [t for t, r in result.items() if r["count"] != r["expected"] or r["decode_errors"]]
    print(f"\n{len(result)} topics; "  # noqa: T201
          + ("all messages arrived and decoded" if not bad else f"incomplete or undecodable: {bad}"))
    if args.skip_graph:
        return 1 if bad else 0
    from unpose_ros.replay import ReplayConfig, run_replay  # noqa: PLC0415
    from unpose_ros.replay_scoring import report  # noqa: PLC0415

    out = args.out or Path(tempfile.mkdtemp(prefix="unpose_demo_"))
    budget = max(10.0, args.timeout - (time.monotonic() - t0) - 40.0)  # 40 s: start-up and shutdown
    print(f"\nnode graph: prior, mapping, tracking, backend as separate processes; replay budget {budget:.0f} s",  # noqa: T201
          flush=True)
    print(f"scoring against {'ground-truth models in ' + str(models) if models else 'the reconstruction'}",  # noqa: T201
          flush=True)
    results = run_replay(ReplayConfig(args.bag, out, args.rate, models=models, time_budget_s=budget,
                                      max_frames=args.max_frames, loops=args.loops))
    print(report(results))  # noqa: T201
    if not args.no_video:
        from unpose_core.eval.overlay_video import write_overlays  # noqa: PLC0415

        drawn = write_overlays(args.bag, out / "bag", out, max_frames=args.max_frames, loops=args.loops)
        print(f"\noverlay video {drawn.video}, contact sheet {drawn.sheet} "  # noqa: T201
              f"({drawn.answered} of {drawn.frames} frames answered by the graph)")
    print(f"\nrecording, models, logs and results.json in {out}")  # noqa: T201
    codes = results["exit_codes"].values()
    graph_failed = results["frames_with_output"] == 0 or any(c not in (0, -2, -15) for c in codes)
    return 1 if bad or graph_failed else 0
