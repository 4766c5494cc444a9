"""Fault injection through real node processes (issue 18): topics in, ``~/stats`` out, no dead node.

Black-box on purpose: each test starts nodes with ``python -m unpose_ros.nodes.runner``, feeds
camera topics or model files, and reads counters from ``~/stats``; none imports a node class.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from typing import TYPE_CHECKING

import numpy as np
import pytest
import torch
from conftest import ROOT
from unpose_msgs.msg import GaussianField as GaussianFieldMsg
from unpose_msgs.msg import ObjectArray

from unpose_core.gaussians.field import GaussianField
from unpose_ros import conversions as cv
from unpose_ros.nodes.model_store import ModelMeta, ModelStore

sys.path.insert(0, str(ROOT / "tests" / "helpers"))
from node_harness import LATCHED, Probe, sample_frames, start_node, stop

if TYPE_CHECKING:
    from collections.abc import Iterator
    from pathlib import Path

NODE_NAMES = {"prior": "unpose_prior", "mapping": "unpose_mapping", "tracking": "unpose_tracking",
              "backend": "unpose_backend"}
FAST_STATS = ("-p", "stats_period_s:=0.3", "-p", "inputs.reliable:=true")
MS = 1_000_000
OBJECT = 11  # the glue: large and unoccluded in the sample bag's first frames


@pytest.fixture
def probe(ros_env: dict[str, str]) -> Iterator[Probe]:
    p = Probe()
    yield p
    p.close()


def _log_ok(log: Path) -> str:
    text = log.read_text()
    assert "Traceback" not in text, text[-3000:]
    assert "context is not valid" not in text, text[-3000:]
    return text


def _stamps(objects: list[ObjectArray]) -> set[int]:
    return {cv.stamp_to_ns(a.header.stamp) for a in objects}


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_every_node_process_stops_on_a_signal_with_exit_0(ros_env: dict[str, str], probe: Probe, tmp_path: Path,
                                                           sig: signal.Signals) -> None:
    """Case 8: the signal, the context and the executor do not race (run in a loop by scripts/signal_loop.sh)."""
    procs = {}
    for short, name in NODE_NAMES.items():
        probe.watch_stats(name)
        procs[short] = start_node([short], ros_env, tmp_path / f"{short}.log", ["-p", "stats_period_s:=0.5"])
    try:
        assert probe.spin_until(lambda: set(probe.stats) == set(NODE_NAMES.values()), 90), probe.stats.keys()
    finally:
        t0 = time.monotonic()
        for p in procs.values():
            p.send_signal(sig)
        codes = {short: stop(p, sig=0) for short, p in procs.items()}  # signal 0: only wait
        seconds = time.monotonic() - t0
    assert codes == dict.fromkeys(NODE_NAMES, 0), {s: (tmp_path / f"{s}.log").read_text()[-2000:] for s in procs}
    assert seconds < 30  # four processes at once, on a loaded machine
    for short in NODE_NAMES:
        _log_ok(tmp_path / f"{short}.log")


def _bad_info(frame_intrinsics: object, k: list[float]) -> object:
    msg = cv.camera_info_from_intrinsics(frame_intrinsics)  # type: ignore[arg-type]
    msg.k = k
    return msg


def test_bad_camera_info_is_counted_and_the_tracking_node_keeps_running(ros_env: dict[str, str], probe: Probe,
                                                                       tmp_path: Path) -> None:
    """Case 1: NaN, inf and 1e-9 px focal lengths are rejected and counted; the next good frame is handled."""
    log = tmp_path / "tracking.log"
    proc = start_node(["tracking"], ros_env, log, FAST_STATS)
    objects = probe.watch("/unpose/objects", ObjectArray)
    probe.watch_stats("unpose_tracking")
    frames = sample_frames(2)
    f = frames[0]
    K = f.intrinsics.K.reshape(-1).tolist()
    bad_ks = [[1e-9, 0, K[2], 0, 1e-9, K[5], 0, 0, 1], [float("nan"), *K[1:]], [K[0], 0, K[2], 0, float("inf"), *K[5:]]]
    try:
        assert probe.wait_for_readers(1, 60)
        time.sleep(1.0)
        for k, bad in enumerate(bad_ks):
            probe.publish_frame(f, f.stamp_ns + k * 100 * MS, info=_bad_info(f.intrinsics, bad))
            # One at a time: on a loaded machine three frames in a burst can overflow the node's input
            # queues (a transport drop, not what this test is about).
            assert probe.spin_until(lambda n=k + 1: probe.counter("unpose_tracking", "frames.bad_camera_info") >= n
                                    and probe.counter("unpose_tracking", "frames.bad") >= n, 30), probe.stats
        good = f.stamp_ns + 10 * 100 * MS
        probe.publish_frame(frames[1], good)
        assert probe.spin_until(lambda: good in _stamps(objects), 60), "no output after bad camera_info"
        assert probe.counter("unpose_tracking", "frames.bad_camera_info") == 3
        assert proc.poll() is None
    finally:
        rc = stop(proc)
    assert rc == 0
    assert not {f.stamp_ns + k * 100 * MS for k in range(3)} & _stamps(objects)  # bad frames made no output
    assert probe.counter("unpose_tracking", "frames.bad") >= 3
    _log_ok(log)


def _write_model(root: Path, object_id: int, field: GaussianField) -> None:
    """A model folder written around the store's checks (what a crash or a bad version could leave)."""
    folder = root / f"object_{object_id}"
    folder.mkdir(parents=True)
    field.save(folder / "field.npz")
    (folder / "meta.json").write_text(json.dumps({"version": 2, "keyframe_ids": [0], "stamp_ns": 1}))


def test_nan_and_empty_model_files_are_skipped_and_the_tracking_node_starts(ros_env: dict[str, str], probe: Probe,
                                                                           tmp_path: Path) -> None:
    """Case 1 (load side): before, a 0-Gaussian model made every later start exit 2 (TrackingError)."""
    root = tmp_path / "m"
    rng = np.random.default_rng(0)
    good = GaussianField.from_points(rng.normal(scale=0.03, size=(500, 3)) + [0, 0, 0.6], np.full((500, 3), 0.5),
                                     np.full(500, 0.004), 0.9)
    assert ModelStore(root).save(ModelMeta(11, 3, [0], 1), good).ok
    nan = good.clone()
    with torch.no_grad():
        nan.means[::2] = float("nan")
    _write_model(root, 10, nan)
    _write_model(root, 1, GaussianField.empty())
    log = tmp_path / "tracking.log"
    probe.watch_stats("unpose_tracking")
    proc = start_node(["tracking"], ros_env, log, ["-p", f"model_dir:={root}", *FAST_STATS])
    try:
        assert probe.spin_until(lambda: "unpose_tracking" in probe.stats, 60), log.read_text()[-3000:]
        time.sleep(1.0)
        assert proc.poll() is None, log.read_text()[-3000:]
    finally:
        rc = stop(proc)
    assert rc == 0
    c = probe.stats["unpose_tracking"]["counters"]
    assert c.get("models.load_errors") == 2, c
    assert c.get("models.reloaded") == 1, c
    _log_ok(log)


def test_stamps_going_back_in_a_running_graph_restart_the_synchronizer(ros_env: dict[str, str], probe: Probe,
                                                                       tmp_path: Path) -> None:
    """Case 3: a second replay (stamps 100 s earlier) into a running tracking node still gets outputs."""
    log = tmp_path / "tracking.log"
    proc = start_node(["tracking"], ros_env, log, FAST_STATS)
    objects = probe.watch("/unpose/objects", ObjectArray)
    probe.watch_stats("unpose_tracking")
    frames = sample_frames(4)
    first = [f.stamp_ns for f in frames[:2]]
    again = [f.stamp_ns - 100_000 * MS for f in frames[2:]]
    try:
        assert probe.wait_for_readers(1, 60)
        time.sleep(1.0)
        for frame, stamp in zip(frames[:2], first, strict=True):
            probe.publish_frame(frame, stamp)
            assert probe.spin_until(lambda s=stamp: s in _stamps(objects), 60)
        for frame, stamp in zip(frames[2:], again, strict=True):
            probe.publish_frame(frame, stamp)
            assert probe.spin_until(lambda s=stamp: s in _stamps(objects), 60), "frames after the reset were dropped"
        assert probe.spin_until(lambda: probe.counter("unpose_tracking", "sync.time_reset") == 1, 10)
        assert proc.poll() is None
    finally:
        rc = stop(proc)
    assert rc == 0
    assert probe.counter("unpose_tracking", "sync.dropped.color.out_of_order") == 0
    _log_ok(log)


def test_an_oversized_frame_is_dropped_before_decoding_and_counted(ros_env: dict[str, str], probe: Probe,
                                                                   tmp_path: Path) -> None:
    """Case 5: an image over inputs.max_pixels costs nothing; the node goes on with the next frame."""
    log = tmp_path / "tracking.log"
    proc = start_node(["tracking"], ros_env, log, [*FAST_STATS, "-p", f"inputs.max_pixels:={640 * 480}"])
    objects = probe.watch("/unpose/objects", ObjectArray)
    probe.watch_stats("unpose_tracking")
    frames = sample_frames(2)
    f = frames[0]
    big = np.zeros((481, 640, 3), np.uint8)  # one row over the limit
    try:
        assert probe.wait_for_readers(1, 60)
        time.sleep(1.0)
        probe.publish_frame(f, f.stamp_ns, color=cv.image_msg(big, "rgb8"))
        good = f.stamp_ns + 100 * MS
        probe.publish_frame(frames[1], good)
        assert probe.spin_until(lambda: good in _stamps(objects), 60)
        assert probe.spin_until(lambda: probe.counter("unpose_tracking", "frames.too_large") == 1, 10)
        assert proc.poll() is None
    finally:
        rc = stop(proc)
    assert rc == 0
    assert f.stamp_ns not in _stamps(objects)
    _log_ok(log)


@pytest.mark.parametrize(("with_output", "rc"), [(0, 1), (3, 0)])
def test_replay_exits_non_zero_when_no_frame_got_an_output(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str], with_output: int,
                                                           rc: int) -> None:
    """Case 3: a replay into a graph that drops everything printed a table of NaN and exited 0."""
    from unpose_ros import replay  # noqa: PLC0415

    monkeypatch.setattr(replay, "run_replay", lambda _cfg: {"frames": 5, "frames_with_output": with_output})
    assert replay.main(["bag", "--out", str(tmp_path), "--no-launch", "--json"]) == rc
    err = capsys.readouterr().err
    assert ("no output for any of the 5 frames" in err) == (rc == 1)


def _map_one_object(ros_env: dict[str, str], probe: Probe, log: Path, *args: str) -> subprocess.Popen[bytes]:
    """prior + mapping in one process, fed the sample bag's first frame: mapping starts object 11."""
    probe.watch_stats("unpose_mapping")
    proc = start_node(["prior", "mapping"], ros_env, log, [*FAST_STATS, "-p", f"objects:=[{OBJECT}]",
                                                             "-p", "session.prior:=none",
                                                             "-p", "session.identity.stable_frames:=1", *args])
    assert probe.wait_for_readers(1, 90), log.read_text()[-3000:]
    time.sleep(1.0)
    probe.publish_frame(sample_frames(1)[0])
    return proc


def test_sigint_while_mapping_optimises_ends_the_process_with_exit_0(ros_env: dict[str, str], probe: Probe,
                                                                      tmp_path: Path) -> None:
    """Case 4: before, SIGINT during a long optimisation aborted after the 10 s join (exit -6)."""
    log = tmp_path / "graph.log"
    proc = _map_one_object(ros_env, probe, log, "-p", "session.init_iterations:=100000")
    try:
        assert probe.spin_until(lambda: probe.counter("unpose_mapping", "mapping.submitted") >= 1, 90), \
            log.read_text()[-3000:]
        time.sleep(2.0)  # well inside the 100,000 steps
    finally:
        t0 = time.monotonic()
        rc = stop(proc, signal.SIGINT)
        seconds = time.monotonic() - t0
    assert rc == 0, log.read_text()[-3000:]
    assert seconds < 15, seconds
    text = _log_ok(log)
    assert "terminate called" not in text


def test_mapping_on_a_full_disk_keeps_publishing_the_model(ros_env: dict[str, str], probe: Probe,
                                                           tmp_path: Path) -> None:
    """Case 2: the model directory on a 16 KiB tmpfs (root only): the save fails, the model is still published.

    The glue's first model is about 1,700 Gaussians, 55 KB: it fits 64 KiB, not 16.
    """
    root = tmp_path / "tiny"
    root.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=16k", "tmpfs", str(root)],  # noqa: S607
                      capture_output=True, check=False).returncode != 0:
        pytest.skip("cannot mount a tmpfs (needs root)")
    log = tmp_path / "graph.log"
    fields = probe.watch("/unpose/gaussian_fields", GaussianFieldMsg, LATCHED)
    try:
        proc = _map_one_object(ros_env, probe, log, "-p", f"model_dir:={root}", "-p", "session.init_iterations:=5")
        try:
            assert probe.spin_until(lambda: any(f.object_id == OBJECT for f in fields), 120), log.read_text()[-3000:]
            assert probe.spin_until(lambda: probe.counter("unpose_mapping", "models.save_failed") >= 1, 20), \
                probe.stats.get("unpose_mapping", {}).get("counters")
            assert proc.poll() is None
        finally:
            rc = stop(proc)
        leftovers = sorted(str(p.relative_to(root)) for p in root.rglob("*.tmp"))
    finally:
        subprocess.run(["umount", "-l", str(root)], check=False)  # noqa: S607
    assert rc == 0
    assert leftovers == []
    assert max(f.count for f in fields if f.object_id == OBJECT) >= 50
    text = _log_ok(log)
    assert "No space left on device" in text and f"object {OBJECT}" in text


def test_a_flickering_id_on_one_region_gets_one_model(ros_env: dict[str, str], probe: Probe, tmp_path: Path) -> None:
    """Case 5: before, ids flickering between 20 and 21 on one region built two identical models."""
    log = tmp_path / "graph.log"
    probe.watch_stats("unpose_prior")
    probe.watch_stats("unpose_mapping")
    proc = start_node(["prior", "mapping"], ros_env, log, [*FAST_STATS, "-p", "session.prior:=none",
                                                             "-p", "session.init_iterations:=3"])
    frame = sample_frames(1)[0]
    region = frame.labels == OBJECT

    def show(object_id: int, k: int) -> None:
        stamp = frame.stamp_ns + k * 100_000_000
        labels = np.where(region, object_id, 0).astype(np.uint16)
        probe.publish_frame(frame, stamp, mask=cv.image_msg(labels, "mono16", stamp, frame.frame_id))
        assert probe.spin_until(lambda: probe.stats.get("unpose_prior", {}).get("last_stamp_ns", 0) >= stamp, 60)

    try:
        assert probe.wait_for_readers(1, 90), log.read_text()[-3000:]
        time.sleep(1.0)
        for k, object_id in enumerate([20, 20, 21, 20, 20, 20, 21, 20, 21, 21, 21]):
            show(object_id, k)
        assert probe.spin_until(lambda: "20" in probe.stats.get("unpose_mapping", {}).get("objects", {}), 60)
        time.sleep(1.0)
    finally:
        rc = stop(proc, signal.SIGINT)
    assert rc == 0, log.read_text()[-3000:]
    assert probe.counter("unpose_prior", "objects.initialized") == 1  # 20, after its third sighting in a row
    assert probe.counter("unpose_prior", "objects.duplicate_refused") == 1  # 21, once it was stable
    assert set(probe.stats["unpose_mapping"]["objects"]) == {"20"}
    _log_ok(log)
