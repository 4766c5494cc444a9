"""The pipeline's stages on their own: candidate verification, the backend stage, the keyframe policy, trust."""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from unpose_core.backend import BackendConfig, GuessPriorConfig
from unpose_core.backend.icp_edges import MODEL_NODE, IcpEdgeConfig
from unpose_core.backend.rigid import pose_error
from unpose_core.backend.synthetic import (
    orbit_keyframes,
    perturb_pose,
    render_real,
    textured_box,
    virtual_views,
    with_pose,
)
from unpose_core.gaussians.keyframe import Keyframe
from unpose_core.pipeline import (
    BackendStage,
    InitialKeyframes,
    KeyframeCandidate,
    SessionConfig,
    candidate_keyframe_id,
    keyframe_policy,
)
from unpose_core.pipeline.records import RelocalizationRequest
from unpose_core.pipeline.verification import verify_candidate
from unpose_core.tracking import ObjectModel

if TYPE_CHECKING:
    from unpose_core.sim.mesh import TexturedMesh

MESH = textured_box(seed=2)


def as_keyframe(kf: object) -> Keyframe:
    return Keyframe(kf.color, kf.depth, kf.mask, kf.intrinsics, kf.T_object_camera,  # type: ignore[attr-defined]
                    certainty=kf.certainty, is_virtual=kf.is_virtual, orthographic=kf.orthographic)  # type: ignore[attr-defined]


def measured_model() -> ObjectModel:
    """The box's surface with its texture, all of it measured (trust 1)."""
    points, colors = MESH.sample_surface(20_000, seed=1)
    model = ObjectModel.from_points(points, colors, max_points=6000)
    return replace(model, weights=np.ones(len(model.points)))


def candidate(T_object_camera: np.ndarray, stamp_ns: int = 1, **kwargs: object) -> KeyframeCandidate:
    kf = as_keyframe(render_real(MESH, T_object_camera))
    return KeyframeCandidate(1, candidate_keyframe_id(stamp_ns), stamp_ns, kf, **kwargs)  # type: ignore[arg-type]


def two_tone_box() -> TexturedMesh:
    """The same box with one solid colour per face (objects whose sides differ)."""
    colours = [(220, 40, 40), (40, 60, 220), (40, 200, 60), (230, 200, 30), (200, 60, 200), (40, 200, 210)]
    atlas = np.zeros((64, 96, 3), np.uint8)
    for k, c in enumerate(colours):
        atlas[(k // 3) * 32:(k // 3 + 1) * 32, (k % 3) * 32:(k % 3 + 1) * 32] = c
    return replace(MESH, texture=atlas)


def two_tone_view() -> tuple[ObjectModel, cKDTree, np.ndarray, Keyframe]:
    """The two-tone box's measured model, its k-d tree, a camera pose and the view rendered there."""
    mesh = two_tone_box()
    points, colors = mesh.sample_surface(20_000, seed=1)
    model = ObjectModel.from_points(points, colors, max_points=6000)
    model = replace(model, weights=np.ones(len(model.points)))
    T = orbit_keyframes(mesh, 4, turns=0.5, elevation_deg=(30.0, 30.0))[1].T_object_camera
    return model, cKDTree(model.points), T, as_keyframe(render_real(mesh, T))


def test_verification_accepts_a_good_view_and_rejects_a_flipped_symmetric_pose() -> None:
    model, tree, T, kf = two_tone_view()
    cfg = SessionConfig().verification
    good = KeyframeCandidate(1, candidate_keyframe_id(1), 1, kf)
    verdict = verify_candidate(good, model, tree, cfg)
    assert verdict.accepted, verdict
    assert verdict.colour_agreement > 0.8
    # The same images at the pose turned 180 deg about the box's z axis: the box is symmetric, so the
    # geometry still fits, but its colours land on the wrong faces.
    flip = np.diag([-1.0, -1.0, 1.0, 1.0])
    flipped = replace(good, keyframe=replace(good.keyframe, T_object_camera=flip @ T))
    verdict = verify_candidate(flipped, model, tree, cfg)
    assert not verdict.accepted
    assert verdict.reason == "colour", verdict
    assert verdict.explained_share > 0.9  # geometry alone would have passed it


def test_an_independent_guess_vouches_for_a_view_whose_colours_changed_but_not_for_a_flip() -> None:
    """A view under other light fails the colour check alone; a guess near its pose vouches for it, not for a flip."""
    model, tree, T, kf = two_tone_view()
    cfg = SessionConfig().verification
    darker = replace(kf, color=(kf.color // 2).astype(np.uint8))  # one stop darker: every face's bright channel is off
    plain = KeyframeCandidate(1, candidate_keyframe_id(1), 1, darker)
    assert verify_candidate(plain, model, tree, cfg).reason == "colour"
    turn = np.eye(4)
    turn[:3, :3] = Rotation.from_rotvec(np.deg2rad([0.0, 3.0, 0.0])).as_matrix()
    vouched = replace(plain, T_object_camera_guess=T @ turn)  # odometry 3 deg off
    verdict = verify_candidate(vouched, model, tree, cfg)
    assert verdict.accepted, verdict
    assert verdict.colour_agreement < cfg.min_colour_agreement  # the colours still disagree: the guess let it in
    # The right colours at the flipped pose, with the guess at the true one: 180 deg from it, so checked.
    flip = np.diag([-1.0, -1.0, 1.0, 1.0])
    flipped = KeyframeCandidate(1, candidate_keyframe_id(2), 2, replace(kf, T_object_camera=flip @ T),
                                T_object_camera_guess=T)
    assert verify_candidate(flipped, model, tree, cfg).reason == "colour"


def test_verification_rejects_far_poses_and_re_registrations_away_from_the_guess() -> None:
    model = measured_model()
    tree = cKDTree(model.points)
    cfg = SessionConfig().verification
    T = orbit_keyframes(MESH, 4, turns=0.5, elevation_deg=(30.0, 30.0))[1].T_object_camera
    off = candidate(T)
    shifted = np.eye(4)
    shifted[:3, 3] = [0.08, 0.0, 0.0]
    off = replace(off, keyframe=replace(off.keyframe, T_object_camera=shifted @ T))
    assert verify_candidate(off, model, tree, cfg).reason == "geometry"
    guess = np.eye(4)
    guess[:3, 3] = [0.0, 0.0, 0.05]
    jumped = candidate(T, registered=True, T_object_camera_guess=guess @ T)
    assert verify_candidate(jumped, model, tree, cfg).reason == "guess_deviation"
    tracked = replace(jumped, registered=False)  # refined from the guess, not re-registered: no veto
    assert verify_candidate(tracked, model, tree, cfg).accepted


@pytest.fixture(scope="module")
def backend() -> tuple[BackendStage, list[Keyframe]]:
    stage = BackendStage(SessionConfig(), object_id=7)
    real = [as_keyframe(k) for k in orbit_keyframes(MESH, 10, turns=0.5, elevation_deg=(30.0, 30.0))]
    virtual = tuple(as_keyframe(v) for v in virtual_views(MESH))
    record = stage.start(InitialKeyframes(True, "", real[0], virtual, None, np.linalg.inv(real[0].T_object_camera)),
                         stamp_ns=5)
    assert record.fixed == frozenset(range(len(virtual) + 1))  # prior views and the first view are fixed
    assert record.stamp_ns == 5
    return stage, real


def test_backend_stage_refuses_candidates_before_a_model_and_duplicates(backend: tuple[BackendStage, list[Keyframe]],
                                                                       ) -> None:
    stage, real = backend
    c = KeyframeCandidate(7, candidate_keyframe_id(10), 10, real[1])
    assert stage.verify(c).reason == "no_model"
    assert stage.verify(replace(c, keyframe_id=0)).reason == "duplicate"


def test_backend_stage_fuses_verified_candidates_and_the_graph_pulls_them_back(
        backend: tuple[BackendStage, list[Keyframe]]) -> None:
    stage, real = backend
    stage.set_model(measured_model())
    rng = np.random.default_rng(0)
    ids, given = {}, []
    for i, kf in enumerate(real[1:], start=1):
        noisy = with_pose(kf, perturb_pose(kf.T_object_camera, 0.003, 0.5, rng))
        given.append(pose_error(noisy.T_object_camera, kf.T_object_camera)[0])
        c = KeyframeCandidate(7, candidate_keyframe_id(i * 10**9), i * 10**9, as_keyframe(noisy))
        verdict, record = stage.offer(c)
        assert verdict.accepted, verdict
        assert record is not None and c.keyframe_id in record.poses
        ids[c.keyframe_id] = kf.T_object_camera
    assert stage.verdicts["accepted"] == len(real) - 1
    record = stage.record()
    assert np.allclose(record.poses[0], real[0].T_object_camera)  # the first view never moves
    before = np.mean(given)
    after = np.mean([pose_error(record.poses[k], T)[0] for k, T in ids.items()])
    assert after < before, (before, after)
    query = as_keyframe(render_real(MESH, real[4].T_object_camera))
    answer = stage.relocalize(RelocalizationRequest(7, 123, query))
    assert answer is not None and answer.stamp_ns == 123  # stamped with the request's frame
    assert pose_error(np.linalg.inv(answer.T_camera_object), real[4].T_object_camera)[0] < 0.01


def test_backend_stage_with_geometric_edges_joins_each_fused_view_to_the_model_and_its_neighbours() -> None:
    cfg = SessionConfig(backend=BackendConfig(icp=IcpEdgeConfig(enabled=True)))
    stage = BackendStage(cfg, object_id=8)
    real = [as_keyframe(k) for k in orbit_keyframes(MESH, 10, turns=0.5, elevation_deg=(30.0, 30.0))]
    virtual = tuple(as_keyframe(v) for v in virtual_views(MESH))
    stage.start(InitialKeyframes(True, "", real[0], virtual, None, np.linalg.inv(real[0].T_object_camera)))
    stage.set_model(measured_model())
    rng = np.random.default_rng(1)
    fused = []
    for i, kf in enumerate(real[1:4], start=1):
        noisy = as_keyframe(with_pose(kf, perturb_pose(kf.T_object_camera, 0.003, 0.5, rng)))
        c = KeyframeCandidate(8, candidate_keyframe_id(i * 10**9), i * 10**9, noisy)
        assert stage.offer(c)[0].accepted
        fused.append(c.keyframe_id)
    assert stage.backend is not None
    geometric = [e for e in stage.backend.graph.edges if e.kind == "icp"]
    assert {e.j for e in geometric if e.i == MODEL_NODE} == set(fused)  # one model edge per fused view
    assert any(e.i != MODEL_NODE for e in geometric)  # and ICP edges to neighbouring views
    assert MODEL_NODE not in stage.record().poses  # the model node is the graph's, not a keyframe


def test_backend_stage_puts_a_candidates_independent_guess_into_the_graph_when_asked() -> None:
    for enabled in (False, True):
        stage = BackendStage(SessionConfig(backend=BackendConfig(guess_prior=GuessPriorConfig(enabled=enabled))), 4)
        real = [as_keyframe(k) for k in orbit_keyframes(MESH, 6, turns=0.25, elevation_deg=(30.0, 30.0))]
        virtual = tuple(as_keyframe(v) for v in virtual_views(MESH))
        stage.start(InitialKeyframes(True, "", real[0], virtual, None, np.linalg.inv(real[0].T_object_camera)))
        stage.set_model(measured_model())
        guess = real[1].T_object_camera.copy()
        guess[:3, 3] += [0.004, 0.0, 0.0]  # 4 mm off, within the verification's guess veto
        c = KeyframeCandidate(4, candidate_keyframe_id(10**9), 10**9, real[1], T_object_camera_guess=guess)
        assert stage.offer(c)[0].accepted
        assert stage.backend is not None
        assert (c.keyframe_id in stage.backend.graph.priors) == enabled


def test_backend_stage_counts_the_keyframe_limit() -> None:
    stage = BackendStage(SessionConfig(max_keyframes=1), object_id=3)
    real = [as_keyframe(k) for k in orbit_keyframes(MESH, 2, turns=0.25, elevation_deg=(30.0, 30.0))]
    stage.start(InitialKeyframes(True, "", real[0], (), None, np.eye(4)))
    stage.set_model(measured_model())
    verdict, record = stage.offer(KeyframeCandidate(3, candidate_keyframe_id(7), 7, real[1]))
    assert (verdict.reason, record) == ("keyframe_limit", None)
    assert stage.verdicts["keyframe_limit"] == 1


def test_keyframe_policy_proposes_new_sides_and_uncovered_views_only_when_tracked_well() -> None:
    cfg = SessionConfig()
    T_oc = orbit_keyframes(MESH, 2, turns=0.25, elevation_deg=(30.0, 30.0))
    T_co0, T_co1 = np.linalg.inv(T_oc[0].T_object_camera), np.linalg.inv(T_oc[1].T_object_camera)
    keyframes = [T_oc[0].T_object_camera]
    assert keyframe_policy.decide(cfg, 0.9, T_co1, keyframes, share=1.0).reason == "new_side"  # 90 deg away
    assert keyframe_policy.decide(cfg, 0.9, T_co0, keyframes, share=1.0).reason == "covered"
    assert keyframe_policy.decide(cfg, 0.9, T_co0, keyframes, share=0.5).reason == "measured_share"
    assert keyframe_policy.decide(cfg, 0.1, T_co1, keyframes, share=0.0).reason == "low_score"


def test_mapping_stage_trusts_only_surface_a_real_keyframe_measured() -> None:
    from unpose_core.pipeline import MappingStage  # noqa: PLC0415

    cfg = SessionConfig(init_iterations=2, mapping=replace(SessionConfig().mapping, init_budget=3000))
    real = as_keyframe(orbit_keyframes(MESH, 2, turns=0.5, elevation_deg=(30.0, 30.0))[0])
    behind = as_keyframe(orbit_keyframes(MESH, 2, turns=0.5, elevation_deg=(30.0, 30.0))[1])  # the far side
    stage = MappingStage(cfg, object_id=1)
    stage.start(InitialKeyframes(True, "", real, (replace(behind, is_virtual=True),), None, np.eye(4)))
    trust = stage.trust()
    means = stage.field.to_arrays().means
    facing = (means @ (real.T_object_camera[:3, 3] / np.linalg.norm(real.T_object_camera[:3, 3]))) > 0.02
    assert trust[facing].mean() > 0.7  # the side the real view saw is measured
    assert trust[~facing].mean() < 0.3  # the side only the "prior" showed is not
    record = stage.record()
    assert record.trust is not None and len(record.trust) == len(record.arrays)
    assert record.keyframe_ids == (0, 1)


def test_mapping_stage_publishes_a_rough_first_model_and_settles_it_later() -> None:
    from unpose_core.pipeline import MappingStage  # noqa: PLC0415

    cfg = SessionConfig(init_iterations=6, first_model_iterations=2,
                        mapping=replace(SessionConfig().mapping, init_budget=3000))
    views = orbit_keyframes(MESH, 2, turns=0.5, elevation_deg=(30.0, 30.0))
    initial = InitialKeyframes(True, "", as_keyframe(views[0]), (replace(as_keyframe(views[1]), is_virtual=True),),
                               None, np.eye(4))
    stage = MappingStage(cfg, object_id=1)
    stage.start(initial)
    assert stage.last_stats is not None and stage.last_stats.iterations == 2
    assert (stage.version, stage.owed_iterations) == (1, 4)
    first = stage.record()
    assert stage.settle()
    assert stage.last_stats.iterations == 4
    assert (stage.version, stage.owed_iterations) == (2, 0)
    assert stage.record().version > first.version
    assert not stage.settle()  # nothing owed: no new version
    assert stage.version == 2
    # All at once when the first pass is not shorter than the whole.
    whole = MappingStage(replace(cfg, first_model_iterations=6), object_id=1)
    whole.start(initial)
    assert whole.owed_iterations == 0 and whole.last_stats is not None and whole.last_stats.iterations == 6


def _labels(*boxes: tuple[int, int, int, int, int]) -> np.ndarray:
    out = np.zeros((240, 320), np.uint16)
    for object_id, y0, y1, x0, x1 in boxes:
        out[y0:y1, x0:x1] = object_id
    return out


def test_identity_gate_waits_for_stable_ids_and_refuses_a_flickering_duplicate() -> None:
    from unpose_core.pipeline.identity import IdentityConfig, IdentityGate  # noqa: PLC0415

    gate = IdentityGate(IdentityConfig(stable_frames=3, min_pixels=400, evict_after_s=5.0))
    a = (20, 40, 120, 40, 120)
    assert gate.observe(0, _labels(a)).ready == ()
    assert gate.observe(10**8, _labels(a)).ready == ()
    assert gate.observe(2 * 10**8, _labels(a)).ready == (20,)  # third consecutive sighting
    gate.mark_modelled(20)
    # The segmenter relabels the same region 21 on and off: never a second model of the same object.
    reports = [gate.observe((3 + k) * 10**8, _labels((21 if k % 2 else 20, 40, 120, 40, 120))) for k in range(8)]
    assert all(21 not in r.ready for r in reports)
    gate2 = IdentityGate(IdentityConfig(stable_frames=1, min_pixels=400))
    gate2.mark_modelled(20)
    gate2.observe(0, _labels(a))
    report = gate2.observe(10**8, _labels((21, 40, 120, 40, 120)))
    assert report.duplicates == ((21, 20),)
    assert gate2.counters["duplicates_refused"] == 1
    # A second, separate object is initialised normally.
    assert gate2.observe(2 * 10**8, _labels(a, (30, 150, 230, 200, 300))).ready == (30,)


def test_identity_gate_counts_swaps_and_evicts_unseen_ids() -> None:
    from unpose_core.pipeline.identity import IdentityConfig, IdentityGate  # noqa: PLC0415

    gate = IdentityGate(IdentityConfig(stable_frames=1, min_pixels=400, evict_after_s=1.0))
    left, right = (40, 120, 20, 100), (40, 120, 200, 280)
    gate.observe(0, _labels((1, *left), (2, *right)))
    gate.mark_modelled(1)
    gate.mark_modelled(2)
    report = gate.observe(10**8, _labels((2, *left), (1, *right)))
    assert report.swaps == ((1, 2),)
    assert gate.swapped(1) and gate.swapped(2)
    assert gate.observe(2 * 10**8, _labels((1, *left))).swaps == ()
    report = gate.observe(2 * 10**9, _labels((1, *left)))
    assert report.evicted == (2,)  # unseen for 1.9 s
    assert not gate.is_modelled(2) and gate.is_modelled(1)


def test_the_measured_share_is_reused_while_the_same_side_is_seen_and_recomputed_on_a_new_model(
        monkeypatch: pytest.MonkeyPatch) -> None:
    from scipy.spatial.transform import Rotation  # noqa: PLC0415
    from test_prior_embedded_shapes import INTR, box_mesh  # noqa: PLC0415

    from unpose_core.gaussians.field import GaussianArrays  # noqa: PLC0415
    from unpose_core.interfaces import RgbdFrame  # noqa: PLC0415
    from unpose_core.pipeline.records import ModelRecord  # noqa: PLC0415
    from unpose_core.pipeline.tracking_stage import TrackingStage  # noqa: PLC0415
    from unpose_core.sim.render import render_rgbd  # noqa: PLC0415
    from unpose_core.tracking import TrackingState  # noqa: PLC0415

    mesh = box_mesh()
    pts, cols = mesh.sample_surface(20_000, seed=0)
    n = len(pts)
    arrays = GaussianArrays(pts.astype(np.float32), np.full(n, 0.002, np.float32),
                            (cols / 255.0).astype(np.float32), np.full(n, 0.9, np.float32))
    stage = TrackingStage(SessionConfig(symmetry=None), 1)
    stage.set_model(ModelRecord(1, 1, arrays, np.ones(n, np.float32)))
    calls: list[int] = []
    measure = stage.measured_share
    monkeypatch.setattr(stage, "measured_share", lambda *a: calls.append(1) or measure(*a))

    def share_at(tilt_deg: float) -> float:  # a turn about the camera's x axis: the camera sees another side
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("xyz", [-150.0 + tilt_deg, 0.0, 30.0], degrees=True).as_matrix()
        T[:3, 3] = [0.0, 0.0, 0.55]
        r = render_rgbd({1: mesh}, {1: T}, INTR)
        assert stage.tracker is not None
        stage.tracker.reset(T)
        outcome = stage.track(RgbdFrame(round(tilt_deg * 1e9), "camera", r.color, r.depth, INTR), r.labels == 1)
        assert outcome.result.state == TrackingState.OK
        return outcome.measured_share

    first = share_at(30.0)
    assert 0.5 < first <= 1.0
    assert share_at(31.0) == first and len(calls) == 1  # 1 deg on: the same side, the same share
    share_at(36.0)
    assert len(calls) == 2
    stage.set_model(ModelRecord(1, 2, arrays, np.ones(n, np.float32)))
    share_at(36.5)
    assert len(calls) == 3  # a new model is measured again


def test_no_keyframe_candidates_once_the_object_has_the_most_keyframes_the_backend_takes() -> None:
    """Past ``max_keyframes`` the backend refuses every candidate: proposing them only loads the graph."""
    from scipy.spatial.transform import Rotation  # noqa: PLC0415
    from test_prior_embedded_shapes import INTR, box_mesh  # noqa: PLC0415

    from unpose_core.gaussians.field import GaussianArrays  # noqa: PLC0415
    from unpose_core.interfaces import RgbdFrame  # noqa: PLC0415
    from unpose_core.pipeline.records import CANDIDATE_ID_BIT, ModelRecord  # noqa: PLC0415
    from unpose_core.pipeline.tracking_stage import TrackingStage  # noqa: PLC0415
    from unpose_core.sim.render import render_rgbd  # noqa: PLC0415

    mesh = box_mesh()
    pts, cols = mesh.sample_surface(20_000, seed=0)
    n = len(pts)
    arrays = GaussianArrays(pts.astype(np.float32), np.full(n, 0.002, np.float32),
                            (cols / 255.0).astype(np.float32), np.full(n, 0.9, np.float32))
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [-120.0, 0.0, 30.0], degrees=True).as_matrix()
    T[:3, 3] = [0.0, 0.0, 0.55]
    r = render_rgbd({1: mesh}, {1: T}, INTR)
    away = np.eye(4)
    away[:3, 3] = [0.0, 0.0, 0.5]  # keyframes that saw the object from far off this view: a new side

    def candidate(keyframes: int) -> bool:
        stage = TrackingStage(SessionConfig(symmetry=None, max_keyframes=2, keyframe_min_score=0.0), 1)
        stage.set_model(ModelRecord(1, 1, arrays, np.ones(n, np.float32)))
        stage.set_keyframe_poses({0: away, **{CANDIDATE_ID_BIT + k: away for k in range(keyframes - 1)}})
        assert stage.tracker is not None
        stage.tracker.reset(T)
        return stage.track(RgbdFrame(10**9, "camera", r.color, r.depth, INTR), r.labels == 1).candidate is not None

    assert candidate(1)
    assert not candidate(2)
