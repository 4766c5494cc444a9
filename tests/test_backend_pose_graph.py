"""Backend pose graph: GTSAM point-residual factors, Huber, per-match weights, fixed prior frames."""

from __future__ import annotations

import numpy as np
import pytest

from unpose_core.backend import BackendConfig, BackendError, Edge, PoseGraph, PoseGraphConfig, PosePrior
from unpose_core.backend.rigid import pose_error
from unpose_core.backend.synthetic import (
    camera_pose,
    orbit_keyframes,
    perturb_pose,
    textured_box,
    virtual_views,
    with_pose,
)


def _mean_err(poses, gt, ids):
    e = np.array([pose_error(poses[i], gt[i]) for i in ids])
    return e[:, 0].mean(), e[:, 1].mean()


def _point_edge(rng, gt, pts, i, j, n=120, noise=5e-4, q=None, certainty=None, outliers=0):
    P = pts[rng.choice(len(pts), n, replace=False)]
    Xi = (P - gt[i][:3, 3]) @ gt[i][:3, :3] + rng.normal(0, noise, (n, 3))
    Xj = (P - gt[j][:3, 3]) @ gt[j][:3, :3]
    Xi[:outliers] += rng.normal(0, 0.05, (outliers, 3))
    q = np.ones(n) if q is None else q
    c = np.ones(n) if certainty is None else certainty
    return Edge(i, j, Xi, Xj, q, c, np.linalg.inv(gt[i]) @ gt[j])


def test_optimisation_of_a_rendered_sequence_halves_the_error_and_keeps_prior_frames_fixed() -> None:
    rng = np.random.default_rng(0)
    mesh = textured_box(seed=1)
    backend = BackendConfig().setup()
    prior_ids = backend.add_virtual_keyframes(virtual_views(mesh))
    prior_before = {i: backend.poses[i] for i in prior_ids}
    gt = {}
    for k, kf in enumerate(orbit_keyframes(mesh, 12)):
        est = kf.T_object_camera if k == 0 else perturb_pose(kf.T_object_camera, 0.02, 5.0, rng)
        update = backend.add_keyframe(with_pose(kf, est))
        gt[update.keyframe_id] = kf.T_object_camera
        if k > 0:
            assert update.edges, f"keyframe {k} got no odometry edge"
    first = next(iter(gt))
    free = [i for i in gt if i != first]
    before = _mean_err(backend.poses, gt, free)
    assert before[0] == pytest.approx(0.02)
    result = backend.optimize()
    after = _mean_err(result.poses, gt, free)
    assert after[0] < 0.5 * before[0]
    assert after[1] < 0.5 * before[1]
    assert after[0] < 3e-3  # in fact about a millimetre: the matches are exact up to SIFT localisation
    assert after[1] < 0.5
    for i, T in prior_before.items():
        assert np.array_equal(result.poses[i], T)  # constants, not variables: bit-identical
    assert np.array_equal(result.poses[first], gt[first])
    assert result.final_error < 0.01 * result.initial_error
    assert set(result.fixed) == {*prior_ids, first}
    assert result.iterations > 0
    # the database holds the refined poses too (loop checks and relocalization use them)
    assert np.allclose(backend.db[free[0]].T_object_camera, result.poses[free[0]])


def _ring(n=10):
    gt = {k: camera_pose(36.0 * k, 30.0, 0.4) for k in range(n)}
    pts = np.random.default_rng(5).uniform(-0.05, 0.05, (3000, 3))
    return gt, pts


def test_huber_keeps_outlier_matches_from_biasing_the_poses() -> None:
    rng = np.random.default_rng(1)
    gt, pts = _ring()
    results = {}
    for k_huber in (2.0, 1e6):  # 1e6: effectively plain least squares
        graph = PoseGraph(PoseGraphConfig(huber_k=k_huber))
        r = np.random.default_rng(2)
        for k, T in gt.items():
            graph.add_node(k, T if k == 0 else perturb_pose(T, 0.02, 5.0, r), fixed=k == 0)
        for k in range(len(gt)):
            graph.add_edge(_point_edge(rng, gt, pts, k, (k + 1) % len(gt), outliers=25))
        res = graph.optimize()
        results[k_huber] = _mean_err(res.poses, gt, list(range(1, len(gt))))
    assert results[2.0][0] < 0.25 * results[1e6][0]  # about 6 mm against 4 cm (clean matches: 0.7 mm)
    assert results[2.0][1] < 0.25 * results[1e6][1]


def test_low_confidence_and_uncertain_prior_matches_are_dropped_or_downweighted() -> None:
    errors = {}
    for q_min, c_min in ((0.3, 0.2), (0.0, 0.0)):
        rng = np.random.default_rng(3)
        gt, pts = _ring(4)
        graph = PoseGraph(PoseGraphConfig(q_min=q_min, c_min=c_min))
        for k, T in gt.items():
            graph.add_node(k, T if k == 0 else perturb_pose(T, 0.01, 2.0, rng), fixed=k == 0)
        n = 100
        # edge 0-1: half its matches are right, half are wrong but have q below q_min
        e = _point_edge(rng, gt, pts, 0, 1, n=n, noise=1e-4, q=np.r_[np.ones(50), np.full(50, 0.1)])
        e.X_i[50:] += 0.01
        graph.add_edge(e)
        # edge 1-2: wrong matches where the prior is uncertain (C < c_min), right ones where it is certain
        e = _point_edge(rng, gt, pts, 1, 2, n=n, noise=1e-4, certainty=np.r_[np.ones(50), np.full(50, 0.1)])
        e.X_i[50:] += 0.01
        graph.add_edge(e)
        graph.add_edge(_point_edge(rng, gt, pts, 2, 3, n=n, noise=1e-4))
        res = graph.optimize()
        assert res.num_residuals == (3 * n - 100 if q_min > 0 else 3 * n)
        errors[q_min] = _mean_err(res.poses, gt, [1, 2, 3])[0]
    assert errors[0.3] < 1e-3
    assert errors[0.3] < 0.5 * errors[0.0]
    # certainty between c_min and 1 weighs a match less: w = sigma^2 / (q C)
    g2 = PoseGraph(PoseGraphConfig())
    g2.add_node(0, gt[0], fixed=True)
    g2.add_node(1, gt[1])
    good = _point_edge(rng, gt, pts, 0, 1, n=n)
    bad = _point_edge(rng, gt, pts, 0, 1, n=n, certainty=np.full(n, 0.25))
    bad.X_i[:] += np.array([0.004, 0.0, 0.0])  # a consistent 4 mm shift (inside the Huber band)
    g2.add_edge(good)
    g2.add_edge(bad)
    shift = np.linalg.norm(g2.optimize().poses[1][:3, 3] - gt[1][:3, 3])
    assert shift < 0.3 * 0.004 * 1.2  # equal weights would move it ~2 mm; C = 0.25 gives ~0.8 mm


def test_unanchored_nodes_are_left_alone_and_a_graph_without_fixed_nodes_is_an_error() -> None:
    gt, pts = _ring(3)
    rng = np.random.default_rng(4)
    graph = PoseGraph()
    for k, T in gt.items():
        graph.add_node(k, T)
    graph.add_edge(_point_edge(rng, gt, pts, 0, 1))
    with pytest.raises(BackendError, match="no fixed node"):
        graph.optimize()
    graph.fixed.add(0)
    res = graph.optimize()
    assert res.skipped == (2,)
    with pytest.raises(BackendError, match="unknown node"):
        graph.add_edge(_point_edge(rng, {**gt, 7: gt[0]}, pts, 0, 7))


def test_a_large_graph_refines_only_the_new_keyframes_neighbourhood_unless_asked_for_all() -> None:
    rng = np.random.default_rng(2)
    mesh = textured_box(seed=3)
    backend = BackendConfig(window_after=8, window_hops=1).setup()
    backend.add_virtual_keyframes(virtual_views(mesh))
    gt = {}
    for k, kf in enumerate(orbit_keyframes(mesh, 12)):
        est = kf.T_object_camera if k == 0 else perturb_pose(kf.T_object_camera, 0.01, 2.0, rng)
        gt[backend.add_keyframe(with_pose(kf, est), detect_loops=False).keyframe_id] = kf.T_object_camera
    last = max(gt)
    window = backend.graph.within(last, 1)
    assert last in window
    assert len(window) < len(backend.graph.poses)
    before = backend.poses
    local = backend.optimize()
    moved = {n for n in before if not np.array_equal(before[n], local.poses[n])}
    assert moved
    assert moved <= window  # everything outside the window held exactly where it was
    assert pose_error(local.poses[last], gt[last])[0] < pose_error(before[last], gt[last])[0]
    assert local.num_edges < len(backend.graph.edges)
    full = backend.optimize(full=True)
    assert full.num_edges > local.num_edges
    free = [i for i in gt if i != min(gt)]
    assert _mean_err(full.poses, gt, free)[0] < _mean_err(local.poses, gt, free)[0]


def test_a_pose_prior_pulls_a_node_by_its_weight_and_places_one_without_edges() -> None:
    gt, pts = _ring(3)
    rng = np.random.default_rng(4)
    guess = gt[1].copy()
    guess[:3, 3] += [0.02, 0.0, 0.0]

    def solve(sigma_m: float, with_edge: bool = True) -> np.ndarray:
        g = PoseGraph()
        g.add_node(0, gt[0], fixed=True)
        g.add_node(1, perturb_pose(gt[1], 0.01, 2.0, rng))
        if with_edge:
            g.add_edge(_point_edge(rng, gt, pts, 0, 1, noise=0.0))
        g.add_prior(1, PosePrior(guess, np.deg2rad(1.0), sigma_m))
        return g.optimize().poses[1]

    loose, tight = solve(1.0), solve(1e-5)
    assert pose_error(loose, gt[1])[0] < 1e-4  # the exact matches win over a loose prior
    assert pose_error(tight, guess)[0] < 1e-3  # a tight prior wins over the matches
    # a node with no edge at all is placed by its prior alone (not skipped as unanchored)
    assert pose_error(solve(0.01, with_edge=False), guess)[0] < 1e-6
    with pytest.raises(BackendError, match="unknown node"):
        PoseGraph().add_prior(5, PosePrior(np.eye(4), 0.1, 0.1))
