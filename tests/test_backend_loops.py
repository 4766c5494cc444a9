"""Backend retrieval and loop closure on an orbit that returns to its start."""

from __future__ import annotations

import numpy as np
import pytest

from unpose_core.backend import BackendConfig, BowIndex, RetrievalConfig, SiftMatcher, View, Vocabulary
from unpose_core.backend.rigid import pose_error
from unpose_core.backend.synthetic import orbit_keyframes, perturb_pose, render_real, textured_box, with_pose


@pytest.fixture(scope="module")
def mesh():
    return textured_box(seed=4)


def test_vocabulary_and_tfidf_retrieval_rank_the_revisited_view_first(mesh) -> None:
    matcher = SiftMatcher()
    kfs = orbit_keyframes(mesh, 8)
    feats = [matcher.extract(View.from_keyframe(k)) for k in kfs]
    index = BowIndex(RetrievalConfig(vocabulary_size=128))
    for i, f in enumerate(feats):
        index.add(i, f.descriptors)
    assert index.vocabulary is not None
    assert index.vocabulary.size == 128
    for i in (0, 3, 6):
        query = matcher.extract(View.from_keyframe(render_real(mesh, perturb_pose(kfs[i].T_object_camera, 0.01, 3.0,
                                                                                   np.random.default_rng(i)))))
        ranked = index.query(query.descriptors, 3)
        assert ranked[0][0] == i
        assert ranked[0][1] > ranked[1][1]
    assert index.query(feats[0].descriptors, 2, exclude={0})[0][0] != 0
    # a fixed vocabulary is never retrained
    fixed = BowIndex(vocabulary=Vocabulary.train(feats[0].descriptors, 16, seed=0))
    fixed.add(0, feats[1].descriptors)
    assert fixed.vocabulary is not None
    assert fixed.vocabulary.size == 16


@pytest.mark.parametrize("window_after", [40, 10])
def test_loop_closure_finds_the_closing_edge_and_corrects_drift(mesh, window_after) -> None:
    rng = np.random.default_rng(0)
    n, turns = 24, 1.2  # 18 deg apart; keyframe 20 is back at keyframe 0's viewpoint
    # window_after = 10: a graph that size solves locally, except after a loop: the loop still closes
    backend = BackendConfig(window_after=window_after).setup()
    gt, order, drift = {}, [], np.eye(4)
    for kf in orbit_keyframes(mesh, n, turns=turns):
        drift = perturb_pose(np.eye(4), 0.0015, 0.4, rng) @ drift
        update = backend.add_keyframe(with_pose(kf, drift @ kf.T_object_camera),
                                      odometry_to=order[-1:])
        gt[update.keyframe_id] = kf.T_object_camera
        order.append(update.keyframe_id)
    loops = [e for e in backend.graph.edges if e.kind == "loop"]
    assert any({e.i, e.j} == {order[20], order[0]} for e in loops)
    for e in loops:  # every verified loop is geometrically right
        dt, dr = pose_error(e.T_i_j, np.linalg.inv(gt[e.i]) @ gt[e.j])
        assert dt < 0.01
        assert dr < 2.0
    before = np.mean([pose_error(backend.poses[i], gt[i])[0] for i in order[1:]])
    result = backend.optimize()
    after = np.mean([pose_error(result.poses[i], gt[i])[0] for i in order[1:]])
    assert after < 0.5 * before


def test_a_loop_that_only_places_the_new_keyframe_is_solved_in_its_window(mesh) -> None:
    # A drift-free orbit: a new view that closes loops to it needs no full solve, only its own window.
    rng = np.random.default_rng(1)
    backend = BackendConfig(window_after=10, window_hops=1).setup()
    order = []
    for kf in orbit_keyframes(mesh, 24, turns=1.2):
        order.append(backend.add_keyframe(kf, odometry_to=order[-1:]).keyframe_id)
    backend.optimize(full=True)
    revisit = orbit_keyframes(mesh, 24, turns=1.2)[1]
    guess = perturb_pose(revisit.T_object_camera, 0.005, 1.0, rng)
    update = backend.add_keyframe(with_pose(revisit, guess), odometry_to=order[-1:])
    assert update.loops, "the revisit closes a loop"
    result = backend.optimize()
    assert result.num_edges < len(backend.graph.edges)  # the window, not the whole graph
    dt, dr = pose_error(result.poses[update.keyframe_id], revisit.T_object_camera)
    assert dt < 0.002
    assert dr < 0.3
