"""``unpose demo``: replay the bundled sample bag across processes and report what arrives per topic.

Two processes talk over DDS exactly as on a robot: ``unpose play`` publishes the bag, ``unpose
monitor`` subscribes to every topic and decodes each message. Later pipeline issues put the node
graph between them.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

from unpose_core.io.bags import BagReader

DEFAULT_BAG = Path(__file__).resolve().parents[1] / "bags" / "lmo_scene2"


def ros_env() -> dict[str, str]:
    """Environment for child processes: localhost-only discovery unless the user chose otherwise."""
    env = dict(os.environ)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    return env


def run_demo(bag: Path, rate: float, timeout_s: float) -> dict[str, dict[str, object]]:
    """Play ``bag`` into a monitor process; returns the monitor's per-topic report."""
    with BagReader(bag) as reader:
        topics = {t: typ for t, (typ, _) in reader.topics.items()}
        expected = {t: n for t, (_, n) in reader.topics.items()}
    with tempfile.TemporaryDirectory(prefix="unpose_demo_") as tmp:
        report, ready = Path(tmp) / "report.json", Path(tmp) / "ready"
        py = [sys.executable, "-m", "unpose_ros.cli"]
        monitor = subprocess.Popen([*py, "monitor", *(f"{t}:{typ}" for t, typ in topics.items()),
                                    "--idle-timeout", "3", "--max-wait", str(timeout_s),
                                    "--json", str(report), "--ready-file", str(ready)], env=ros_env())
        try:
            deadline = time.monotonic() + 30
            while not ready.exists() and monitor.poll() is None and time.monotonic() < deadline:
                time.sleep(0.05)
            subprocess.run([*py, "play", str(bag), "--rate", str(rate)], env=ros_env(), check=True,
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
    """Command-line entry point; exit 1 if any topic lost messages or failed to decode."""
    p = argparse.ArgumentParser(prog="unpose demo", description=__doc__)
    p.add_argument("--bag", type=Path, default=DEFAULT_BAG)
    p.add_argument("--rate", type=float, default=1.0, help="playback speed factor, 0 = as fast as possible")
    p.add_argument("--timeout", type=float, default=300.0, help="seconds before giving up")
    args = p.parse_args(argv)
    result = run_demo(args.bag, args.rate, args.timeout)
    bad = [t for t, r in result.items() if r["count"] != r["expected"] or r["decode_errors"]]
    print(f"\n{len(result)} topics; "  # noqa: T201 - CLI output
          + ("all messages arrived and decoded" if not bad else f"incomplete or undecodable: {bad}"))
    return 1 if bad else 0
