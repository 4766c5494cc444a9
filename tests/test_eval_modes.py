"""Estimation modes: per-frame uses no earlier pose (bench loop, UnposeMethod, baseline); tracking starts
from the model alone; the baseline's reference veto is unpose's."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_eval_protocol import SMALL, coloured_box

from unpose_core.config_overrides import apply_overrides
from unpose_core.eval import baseline as baseline_module
from unpose_core.eval import bench
from unpose_core.eval.baseline import BaselineConfig, ObservedPointsBaseline
from unpose_core.eval.bench import BenchConfig, run_bench
from unpose_core.eval.methods import PoseResult, Reconstruction
from unpose_core.eval.protocol import (
    ObjectSequence,
    noisy_odometry,
    reference_views,
    select_references,
    select_test_frames,
)
from unpose_core.eval.unpose_method import UnposeMethod, UnposeMethodConfig
from unpose_core.io.bop import BopScene
from unpose_core.pipeline.verification import deviates_from_guess
from unpose_core.sim.sequence import SequenceConfig, write_sequence
from unpose_core.tracking import Tracker, TrackingState, TrackResult

if TYPE_CHECKING:
    from collections.abc import Sequence
    from pathlib import Path

    from unpose_core.eval.protocol import EstimationMode, Observation, ReferenceView
    from unpose_core.interfaces import RgbdFrame


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("syn_modes")
    write_sequence(SequenceConfig(coloured_box(root / "box.ply"), n_frames=10, intrinsics=SMALL, seed=5),
                   root / "data", progress=False)
    return root / "data"


@dataclass
class RecordingMethod:
    """A fake method that 'tracks' by returning its previous estimate whenever it is allowed to."""

    name: str = "recording"
    reference_pose: np.ndarray | None = None
    calls: list[tuple[int, str, bool]] = field(default_factory=list)
    previous: np.ndarray | None = None

    def reconstruct(self, references: Sequence[ReferenceView]) -> Reconstruction:
        first = references[0].T_object_camera
        assert first is not None
        self.previous = np.linalg.inv(first)  # what a tracker left at the first reference would hold
        return Reconstruction(np.zeros((10, 3)), None, {references[0].observation.im_id: first})

    def estimate(self, observation: Observation, *, mode: EstimationMode, restart: bool = False) -> PoseResult:
        self.calls.append((observation.im_id, mode, restart))
        if mode == "per-frame" or restart:
            self.previous = None
        T = self.previous  # None: 'registration alone' fails in this fake
        out = PoseResult(T)
        self.previous = np.eye(4) if T is None else T
        return out


def _run_with(method: RecordingMethod, monkeypatch: pytest.MonkeyPatch, synthetic: Path, tmp_path: Path,
              estimation: EstimationMode) -> bench.BenchResults:
    monkeypatch.setattr(bench, "method_registry", lambda: {"recording": lambda seed, options=(): method})
    return run_bench(BenchConfig("recording", synthetic, tmp_path, views=(1,), settings=("known",),
                                 estimation=estimation))


def test_bench_per_frame_mode_hands_no_earlier_pose_to_the_method(synthetic: Path, tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    method = RecordingMethod()
    results = _run_with(method, monkeypatch, synthetic, tmp_path, "per-frame")
    run = results.runs[0]
    assert results.estimation == "per-frame" and run.estimation == "per-frame"
    assert [c[1] for c in method.calls] == ["per-frame"] * len(run.frames) > []
    # every frame failed: nothing leaked from the reference or from earlier frames
    assert all(f.T_est is None for f in run.frames)
    assert run.summary.failures == len(run.frames)


def test_bench_tracking_restarts_on_the_first_test_frame_only(synthetic: Path, tmp_path: Path,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    method = RecordingMethod()
    results = _run_with(method, monkeypatch, synthetic, tmp_path, "tracking")
    restarts = [c[2] for c in method.calls]
    assert restarts[0] is True and not any(restarts[1:])
    assert {c[1] for c in method.calls} == {"tracking"}
    run = results.runs[0]
    # the first frame had only the model (the reference's pose was dropped), later ones track from it
    assert run.frames[0].T_est is None and all(f.T_est is not None for f in run.frames[1:])
    assert results.to_json()["estimation"] == "tracking"


@dataclass
class Recorder:
    calls: list[str] = field(default_factory=list)

    def result(self, name: str) -> TrackResult:
        self.calls.append(name)
        return TrackResult(np.eye(4), TrackingState.OK, 0.9, 1.0, 0.0)


class FakeTracker:
    def __init__(self, log: Recorder) -> None:
        self.log = log

    def reset(self, T_camera_object: np.ndarray | None = None) -> None:
        self.log.calls.append(f"reset {T_camera_object is None}")


def test_unpose_method_registers_per_frame_and_tracks_from_a_reset_tracker(synthetic: Path,
                                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    method = UnposeMethod("unpose", 0, UnposeMethodConfig())
    log = Recorder()
    tracker = FakeTracker(log)
    monkeypatch.setattr(method.session, "register", lambda frame, mask: log.result("register"))
    monkeypatch.setattr(method.session, "track", lambda frame, mask, add_keyframes=None: log.result("track"))
    monkeypatch.setattr(type(method.session), "tracker", property(lambda _: tracker))
    monkeypatch.setattr(method, "T_gt_ours", np.eye(4), raising=False)  # set by reconstruct(), skipped here
    scene = BopScene(synthetic / "test" / "000001")
    obs = ObjectSequence(scene, scene.object_ids[0]).observe(scene.image_ids[3])
    for _ in range(3):
        method.estimate(obs, mode="per-frame")
    assert log.calls == ["register"] * 3
    log.calls.clear()
    method.estimate(obs, mode="tracking", restart=True)
    method.estimate(obs, mode="tracking")
    assert log.calls == ["reset True", "track", "track"]  # reset to no pose, then tracked


def test_unpose_method_holds_each_estimated_reference_as_far_as_its_odometry_drifted(
        synthetic: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    scene = BopScene(synthetic / "test" / "000001")
    seq = ObjectSequence(scene, scene.object_ids[0])
    views = reference_views(seq, select_references(seq, 3), "estimated", noisy_odometry(seq, seed=0))
    seen: dict[int, float | None] = {}
    track = Tracker.track

    def spy(self: Tracker, frame: RgbdFrame, mask: np.ndarray, **kwargs: Any) -> TrackResult:
        seen[frame.stamp_ns] = kwargs.get("guess_rotation_sigma_deg")
        return track(self, frame, mask, **kwargs)

    monkeypatch.setattr(Tracker, "track", spy)
    cfg = apply_overrides(UnposeMethodConfig(), ("session.init_iterations=15", "session.keyframe_iterations=8"))
    UnposeMethod("unpose", 0, cfg).reconstruct(views)
    # Each later reference reaches the tracker with its own sigma (through session and tracking stage).
    assert seen == {v.observation.im_id: v.odometry_rotation_sigma_deg for v in views[1:]}
    assert all(s is not None and s > 0 for s in seen.values())


def test_baseline_per_frame_ignores_its_previous_estimate_and_tracking_uses_it(synthetic: Path) -> None:
    scene = BopScene(synthetic / "test" / "000001")
    seq = ObjectSequence(scene, scene.object_ids[0])
    refs = select_references(seq, 3)
    # a crippled global registration: only ICP from a good previous pose can succeed
    method = ObservedPointsBaseline(BaselineConfig(ransac_iterations=1), seed=0)
    method.reconstruct(reference_views(seq, refs, "known"))
    im_id = select_test_frames(seq, refs)[2]
    obs, T_gt = seq.observe(im_id), seq.gt[im_id].T_camera_object
    wrong = np.eye(4)
    wrong[:3, :3] = Rotation.from_euler("xyz", [90, 0, 45], degrees=True).as_matrix()
    wrong[:3, 3] = T_gt[:3, 3] + 0.2

    def per_frame_with(previous: np.ndarray) -> np.ndarray:
        method._previous = previous  # noqa: SLF001
        T = method.estimate(obs, mode="per-frame").T_camera_object
        assert T is not None
        return T

    np.testing.assert_allclose(per_frame_with(T_gt), per_frame_with(wrong))  # a function of the frame alone
    near = T_gt.copy()
    near[:3, 3] += 0.003
    method._previous = near  # noqa: SLF001
    tracked = method.estimate(obs, mode="tracking").T_camera_object
    assert tracked is not None
    assert np.linalg.norm(tracked[:3, 3] - T_gt[:3, 3]) < 0.005
    method._previous = near  # noqa: SLF001
    restarted = method.estimate(obs, mode="tracking", restart=True).T_camera_object
    np.testing.assert_allclose(restarted, per_frame_with(wrong))  # restart = the model alone


def test_baseline_applies_unposes_veto_function_with_the_same_tolerances() -> None:
    base, unpose = BaselineConfig(), UnposeMethodConfig().session.verification
    assert (base.max_odometry_deviation_m, base.max_odometry_deviation_deg) == (unpose.max_guess_deviation_m,
                                                                                unpose.max_guess_deviation_deg)
    assert baseline_module.deviates_from_guess is deviates_from_guess  # one function, not a copy
    guess, far, turned = np.eye(4), np.eye(4), np.eye(4)
    far[:3, 3] = [0.0, 1.01 * base.max_odometry_deviation_m, 0]
    turned[:3, :3] = Rotation.from_euler("z", base.max_odometry_deviation_deg + 1, degrees=True).as_matrix()
    assert deviates_from_guess(far, guess, base.max_odometry_deviation_m, base.max_odometry_deviation_deg)
    assert deviates_from_guess(turned, guess, base.max_odometry_deviation_m, base.max_odometry_deviation_deg)
    assert not deviates_from_guess(guess, guess, base.max_odometry_deviation_m, base.max_odometry_deviation_deg)


def test_baseline_drops_a_reference_that_odometry_contradicts(synthetic: Path) -> None:
    scene = BopScene(synthetic / "test" / "000001")
    seq = ObjectSequence(scene, scene.object_ids[0])
    refs = select_references(seq, 3)
    # odometry that puts the later references 10 cm off: any fit that is not its refinement is vetoed
    odo = {}
    for i in seq.image_ids:  # T_first_camera, as protocol.noisy_odometry gives it
        odo[i] = seq.gt[refs[0]].T_camera_object @ np.linalg.inv(seq.gt[i].T_camera_object)
        if i != refs[0]:
            odo[i][:3, 3] += [0.10, 0, 0]
    recon = ObservedPointsBaseline(seed=0).reconstruct(reference_views(seq, refs, "estimated", odo))
    assert set(recon.reference_poses) == {refs[0]}  # both later references contradicted: left out
    no_odo = ObservedPointsBaseline(seed=0).reconstruct(reference_views(seq, refs, "estimated"))
    assert set(no_odo.reference_poses) == set(refs)  # without odometry: no guess, no veto
