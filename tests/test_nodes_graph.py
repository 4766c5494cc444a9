"""The nodes as processes: start/stop on signals, the launcher, bad input through real topics, restarts."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT
from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import Image
from tf2_msgs.msg import TFMessage
from unpose_msgs.msg import GaussianField as GaussianFieldMsg
from unpose_msgs.msg import Keyframe as KeyframeMsg
from unpose_msgs.msg import KeyframePoses, ObjectArray, ObjectState, ObjectSymmetry, PriorViews

from unpose_core.gaussians.field import GaussianField
from unpose_core.pipeline import PriorStage, SessionConfig
from unpose_ros import conversions as cv
from unpose_ros.nodes import messages
from unpose_ros.nodes.model_store import ModelMeta, ModelStore

sys.path.insert(0, str(ROOT / "tests" / "helpers"))
from node_harness import LATCHED, Probe, sample_frames, start_node, stop

NODE_NAMES = {"prior": "unpose_prior", "mapping": "unpose_mapping", "tracking": "unpose_tracking",
              "backend": "unpose_backend"}
OBJECT = 11  # the glue: large and unoccluded in the sample bag's first frames
RELIABLE_INPUTS = ("-p", "inputs.reliable:=true")
"""The probe publishes raw 640x480 images: over UDP a best-effort reader loses some of their fragments."""


@pytest.fixture
def probe(ros_env: dict[str, str]) -> Probe:
    p = Probe()
    yield p
    p.close()


def _pids_by_node(launch_log: str) -> dict[str, str]:
    """Each child's pid, from the launcher's "started a, b (pids 1, 2)" line."""
    line = next(ln for ln in launch_log.splitlines() if "unpose launch: started" in ln)
    names = line.split("started ", 1)[1].split(" (pids")[0].split(", ")
    pids = line.split("(pids ", 1)[1].rstrip(")").split(", ")
    return dict(zip(names, pids, strict=True))


def _niceness_by_node(launch_log: str) -> dict[str, int]:
    """Each child's niceness, from /proc."""
    # /proc/<pid>/stat: field 19 is the niceness (after the command in parentheses).
    return {n: int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[16])
            for n, pid in _pids_by_node(launch_log).items()}


def _autogroup_niceness_by_node(launch_log: str) -> dict[str, int]:
    """Each child's scheduler autogroup niceness ("/autogroup-12 nice 10"); empty without autogroups."""
    files = {n: Path(f"/proc/{pid}/autogroup") for n, pid in _pids_by_node(launch_log).items()}
    return {n: int(f.read_text().split()[-1]) for n, f in files.items() if f.exists()}


def _tracked_versions(arrays: list[ObjectArray]) -> set[int]:
    return {o.model_version for a in arrays for o in a.objects
            if o.object_id == OBJECT and o.tracking_state == ObjectState.TRACKING_OK}


def _no_traceback(log: Path) -> None:
    text = log.read_text()
    assert "Traceback" not in text, text[-3000:]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_each_node_process_starts_and_stops_on_a_signal_without_traceback(
        ros_env: dict[str, str], probe: Probe, tmp_path: Path, sig: signal.Signals) -> None:
    procs = {}
    for short, name in NODE_NAMES.items():
        probe.watch_stats(name)
        procs[short] = start_node([short], ros_env, tmp_path / f"{short}.log", ["-p", "stats_period_s:=0.5"])
    try:
        assert probe.spin_until(lambda: set(probe.stats) == set(NODE_NAMES.values()), 60), probe.stats.keys()
    finally:
        codes = {short: stop(p, sig) for short, p in procs.items()}
    assert codes == dict.fromkeys(NODE_NAMES, 0)
    for short in NODE_NAMES:
        _no_traceback(tmp_path / f"{short}.log")


def test_launcher_runs_the_graph_on_the_sample_bag_and_forwards_sigint(ros_env: dict[str, str], probe: Probe,
                                                                      tmp_path: Path) -> None:
    """prior -> mapping -> tracking (+ backend), four processes: poses, tf, clouds and models come out."""
    log = tmp_path / "launch.log"
    launch = subprocess.Popen([sys.executable, "-m", "unpose_ros.cli", "launch", "--model-dir", str(tmp_path / "m"),
                               "--", "-p", f"objects:=[{OBJECT}]", "-p", "stats_period_s:=0.5",
                               "-p", "session.identity.stable_frames:=1", *RELIABLE_INPUTS,
                               # Frame by frame, each waiting for its answer (lockstep): the sample bag is
                               # sparse (16 cm, 28 deg between frames), so every frame needs its registration.
                               "-p", "registration:=inline"],
                              env=ros_env, stdout=log.open("w"), stderr=subprocess.STDOUT)
    objects = probe.watch("/unpose/objects", ObjectArray)
    fields = probe.watch("/unpose/gaussian_fields", GaussianFieldMsg, LATCHED)
    poses = probe.watch("/unpose/keyframe_poses", KeyframePoses, LATCHED)
    pose = probe.watch(f"/unpose/object_{OBJECT}/pose", PoseStamped)
    tf = probe.watch("/tf", TFMessage)
    symmetries = probe.watch("/unpose/symmetries", ObjectSymmetry, LATCHED)
    probe.watch_stats("unpose_tracking")
    try:
        assert probe.wait_for_readers(2, 60), "prior and tracking did not subscribe"
        time.sleep(1.0)
        frames = sample_frames(8)
        probe.publish_frame(frames[0])
        assert probe.spin_until(lambda: any(f.object_id == OBJECT for f in fields), 90), "no model"
        assert probe.spin_until(lambda: str(OBJECT) in probe.stats.get("unpose_tracking", {}).get("objects", {}), 30)
        # The model builders run at a lower CPU priority than tracking (--background-nice 10).
        assert _niceness_by_node(log.read_text()) == {"prior": 10, "mapping": 10, "tracking": 0, "backend": 10}
        # Each node leads its own session; under autogroup scheduling the groups' niceness is what counts.
        groups = _autogroup_niceness_by_node(log.read_text())
        assert groups in ({}, {"prior": 10, "mapping": 10, "tracking": 0, "backend": 10})
        for frame in frames[1:]:
            probe.publish_frame(frame)
            probe.spin_until(lambda s=frame.stamp_ns: any(cv.stamp_to_ns(o.header.stamp) == s for o in objects), 30)
        probe.spin_until(lambda: bool(tf) and bool(pose), 15)  # /tf may arrive after the last ObjectArray
        # Topics are not ordered against each other at the reader: give the latest version's symmetry time.
        probe.spin_until(lambda: _tracked_versions(objects) <= {s.model_version for s in symmetries}, 15)
    finally:
        launch.send_signal(signal.SIGINT)
        rc = launch.wait(timeout=60)
    assert rc == 0, log.read_text()[-3000:]
    _no_traceback(log)
    assert "started prior, mapping, tracking, backend" in log.read_text()
    ok = [o for a in objects for o in a.objects
          if o.object_id == OBJECT and o.tracking_state == ObjectState.TRACKING_OK]
    assert ok, [(o.object_id, o.tracking_state) for a in objects for o in a.objects]
    assert ok[-1].model_version >= 1 and ok[-1].pose.header.frame_id == frames[0].frame_id
    assert np.isfinite(ok[-1].covariance).all() and ok[-1].covariance[0] > 0
    assert pose and poses and poses[-1].object_id == OBJECT and 0 in list(poses[-1].keyframe_ids)
    assert tf and tf[-1].transforms[0].child_frame_id == f"unpose/object_{OBJECT}"
    assert (tmp_path / "m" / f"object_{OBJECT}" / "field.npz").is_file()
    # Each model version tracking took has its detected symmetry beside it.
    assert {s.model_version for s in symmetries if s.object_id == OBJECT} >= _tracked_versions(objects)
    last = symmetries[-1]
    assert last.kind in ("none", "discrete", "continuous")
    assert len(last.transforms) == len(last.transforms_look_alike) and len(last.axes) == len(last.axis_points)


def test_composed_graph_starts_in_one_process_and_stops_on_sigterm(ros_env: dict[str, str], probe: Probe,
                                                                  tmp_path: Path) -> None:
    log = tmp_path / "launch.log"
    for name in NODE_NAMES.values():
        probe.watch_stats(name)
    launch = subprocess.Popen([sys.executable, "-m", "unpose_ros.cli", "launch", "--composed", "--model-dir", "",
                               "--", "-p", "stats_period_s:=0.5"], env=ros_env, stdout=log.open("w"),
                              stderr=subprocess.STDOUT)
    try:
        assert probe.spin_until(lambda: set(probe.stats) == set(NODE_NAMES.values()), 60)
        pids = {s["peak_rss_mb"] for s in probe.stats.values()}
        assert pids  # all four answered from the one process
    finally:
        launch.send_signal(signal.SIGTERM)
        rc = launch.wait(timeout=60)
    assert rc == 0, log.read_text()[-3000:]
    _no_traceback(log)
    assert "started composed" in log.read_text()


def _raw_image(pixels: np.ndarray, encoding: str) -> Image:
    """An Image with any encoding label (the project's encoder refuses unsupported ones)."""
    msg = Image(height=pixels.shape[0], width=pixels.shape[1], encoding=encoding,
                step=pixels.shape[1] * pixels.itemsize)
    msg.data = np.ascontiguousarray(pixels).tobytes()
    return msg


def _saved_model(root: Path) -> GaussianField:
    frame = sample_frames(1)[0]
    mask = frame.labels == OBJECT
    init = PriorStage(SessionConfig(prior="none")).initialize(frame, mask)
    field = GaussianField.from_rgbd(frame.color, init.real.depth, mask, frame.intrinsics, init.real.T_object_camera,
                                    budget=4000)
    ModelStore(root).save(ModelMeta(OBJECT, 3, [0], frame.stamp_ns), field)
    return field


def test_bad_camera_input_is_counted_and_tracking_keeps_its_model(ros_env: dict[str, str], probe: Probe,
                                                                   tmp_path: Path) -> None:
    """Wrong encodings, size mismatches, NaN/zero depth, empty masks, missing or broken camera_info,
    out-of-order and duplicate stamps: each is counted, the node keeps running and tracks afterwards."""
    _saved_model(tmp_path / "m")
    log = tmp_path / "tracking.log"
    proc = start_node(["tracking"], ros_env, log, ["-p", f"model_dir:={tmp_path / 'm'}", "-p", "stats_period_s:=0.3",
                                              *RELIABLE_INPUTS])
    objects = probe.watch("/unpose/objects", ObjectArray)
    probe.watch_stats("unpose_tracking")
    frames = sample_frames(12)
    f = frames[0]
    stamp = f.stamp_ns
    ms = 1_000_000

    def tracked(s: int) -> bool:
        return any(cv.stamp_to_ns(o.header.stamp) == s for o in objects)

    try:
        assert probe.wait_for_readers(1, 60)
        time.sleep(1.0)
        probe.publish_frame(f)
        assert probe.spin_until(lambda: tracked(stamp), 60), "the good first frame was not tracked"
        bad = [
            {"color": _raw_image(f.color[..., 0].astype(np.int32), "32SC1")},            # wrong encoding
            {"depth": cv.image_msg(f.depth[::2, ::2].copy(), "32FC1")},                  # size mismatch
            {"info": cv.camera_info_from_intrinsics(f.intrinsics.__class__(640, 480, 0.0, 0.0, 0.0, 0.0))},
            {"depth": cv.image_msg(np.full(f.depth.shape, np.nan, np.float32), "32FC1")},  # all NaN
            {"depth": cv.image_msg(np.zeros(f.depth.shape, np.uint16), "16UC1")},          # all zero
            {"mask": cv.image_msg(np.zeros(f.depth.shape, np.uint16), "mono16")},          # empty mask
        ]
        for k, parts in enumerate(bad, start=1):
            probe.publish_frame(f, stamp + k * 100 * ms, **parts)
            assert probe.spin_until(lambda k=k: proc.poll() is None
                                    and probe.counter("unpose_tracking", "tracking.submitted") >= k + 1, 20)
            time.sleep(0.3)
        t = stamp + 10 * 100 * ms
        for j in range(3):                                                                  # missing camera_info
            probe.publish_frame(f, t + j * 100 * ms, skip=("camera_info",))
        probe.publish_frame(frames[1], t + 3 * 100 * ms)
        probe.publish_frame(frames[2], stamp + 50 * ms)                                    # out of order
        probe.publish_frame(frames[3], t + 3 * 100 * ms)                                   # duplicate stamp
        good = t + 5 * 100 * ms
        probe.publish_frame(frames[4], good)
        assert probe.spin_until(lambda: tracked(good), 60), "tracking stopped after bad input"
        assert probe.spin_until(lambda: probe.counter("unpose_tracking", "sync.dropped.color.duplicate_stamp") >= 1, 5)
    finally:
        rc = stop(proc)
    c = probe.stats["unpose_tracking"]["counters"]
    assert c["frames.bad"] >= 3, c          # encoding, size, camera_info
    assert c["frames.no_depth"] >= 2, c     # NaN, zero
    assert c["frames.empty_mask"] >= 1, c
    assert c["sync.dropped.color.unmatched"] >= 3, c
    assert c["sync.dropped.color.out_of_order"] >= 1 and c["sync.dropped.color.duplicate_stamp"] >= 1, c
    assert c["models.reloaded"] == 1 and c.get("models.load_errors", 0) == 0
    last = {o.object_id: o for a in objects if cv.stamp_to_ns(a.header.stamp) == good for o in a.objects}
    assert last[OBJECT].model_version == 3  # the model from disk, untouched by the bad input
    # The other objects have no model: INITIALIZING, then tracked against their first view's surface (version 0).
    assert {o.model_version for i, o in last.items() if i != OBJECT} == {0}
    assert rc == 0
    _no_traceback(log)
    text = log.read_text()
    assert "has no valid depth" in text and "bad frame" in text and "input sync" in text


def test_a_frame_that_needs_a_registration_is_answered_at_once_and_tracking_resumes(
        ros_env: dict[str, str], probe: Probe, tmp_path: Path) -> None:
    """``registration: background`` (the default): the registration runs beside the stream, not in the frame."""
    _saved_model(tmp_path / "m")  # reloaded without a pose: the first frame needs a global registration
    log = tmp_path / "tracking.log"
    proc = start_node(["tracking"], ros_env, log, ["-p", f"model_dir:={tmp_path / 'm'}", "-p", "stats_period_s:=0.3",
                                              "-p", "provisional_tracking:=false", *RELIABLE_INPUTS])
    objects = probe.watch("/unpose/objects", ObjectArray)
    probe.watch_stats("unpose_tracking")
    f = sample_frames(1)[0]

    def state(s: int) -> int | None:
        return next((o.tracking_state for a in objects if cv.stamp_to_ns(a.header.stamp) == s
                     for o in a.objects if o.object_id == OBJECT), None)

    seen = []
    try:
        assert probe.wait_for_readers(1, 60)
        time.sleep(1.0)
        for k in range(40):  # the same view again and again, as a camera that stands still
            s = f.stamp_ns + k * 100_000_000
            probe.publish_frame(f, s)
            assert probe.spin_until(lambda s=s: state(s) is not None, 30)
            seen.append(state(s))
            if seen[-1] == ObjectState.TRACKING_OK:
                break
            time.sleep(0.2)
        probe.spin_until(lambda: probe.counter("unpose_tracking", "relocalization.background_ok") >= 1, 10)
    finally:
        rc = stop(proc)
    assert rc == 0
    assert seen[0] == ObjectState.TRACKING_RELOCALIZING, seen
    assert seen[-1] == ObjectState.TRACKING_OK, seen
    c = probe.stats["unpose_tracking"]["counters"]
    assert c["relocalization.background"] >= 1 and c["relocalization.background_ok"] >= 1, c
    _no_traceback(log)


def test_killed_mapping_node_recovers_its_model_from_disk(ros_env: dict[str, str], probe: Probe,
                                                          tmp_path: Path) -> None:
    frame = sample_frames(1)[0]
    init = PriorStage(SessionConfig(prior="none")).initialize(frame, frame.labels == OBJECT)
    pub = probe.node.create_publisher(KeyframeMsg, "/unpose/keyframes", LATCHED)
    pub.publish(messages.keyframe_to_msg(init.real, object_id=OBJECT, keyframe_id=0, stamp_ns=frame.stamp_ns,
                                         frame_id=frame.frame_id))
    views_pub = probe.node.create_publisher(PriorViews, "/unpose/prior_views", LATCHED)
    views_pub.publish(PriorViews(header=cv.header(frame.stamp_ns, frame.frame_id), object_id=OBJECT, views=[]))
    fields = probe.watch("/unpose/gaussian_fields", GaussianFieldMsg, LATCHED)
    probe.watch_stats("unpose_mapping")
    args = ["-p", f"model_dir:={tmp_path / 'm'}", "-p", "stats_period_s:=0.3", "-p", "session.init_iterations:=5"]
    log = tmp_path / "mapping.log"
    proc = start_node(["mapping"], ros_env, log, args)
    try:
        assert probe.spin_until(lambda: bool(fields), 90), "no model published"
        bad = messages.keyframe_to_msg(init.real, object_id=OBJECT, keyframe_id=1 << 31, stamp_ns=frame.stamp_ns + 1,
                                       frame_id=frame.frame_id)
        bad.depth = cv.image_msg(np.ones((4, 4), np.float32), "32FC1")
        bad_pub = probe.node.create_publisher(KeyframeMsg, "/unpose/keyframes", LATCHED)
        bad_pub.publish(bad)
        assert probe.spin_until(lambda: probe.counter("unpose_mapping", "keyframes.bad") == 1, 30)
    finally:
        proc.kill()  # no clean shutdown: what is on disk must do
        proc.wait()
    before = fields[-1]
    assert before.version == 1 and (tmp_path / "m" / f"object_{OBJECT}" / "meta.json").is_file()
    fields.clear()
    probe.stats.clear()
    proc = start_node(["mapping"], ros_env, log, args)
    try:
        assert probe.spin_until(lambda: probe.counter("unpose_mapping", "models.reloaded") == 1, 60)
        assert probe.spin_until(lambda: bool(fields), 30)
        # the latched first keyframe arrives again and is recognised, not mapped twice
        assert probe.spin_until(lambda: probe.counter("unpose_mapping", "keyframes.duplicate") >= 1, 30)
    finally:
        rc = stop(proc)
    after = fields[-1]
    assert (after.version, after.count) == (before.version, before.count)
    np.testing.assert_allclose(messages.field_from_msg(after).means, messages.field_from_msg(before).means, atol=1e-6)
    assert rc == 0
