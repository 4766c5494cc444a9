"""Geometric pose-graph edges: point-to-plane ICP between keyframe clouds (Open3D), solved by GTSAM."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from unpose_core._open3d import o3d
from unpose_core.backend import BackendConfig, Edge, PoseGraph
from unpose_core.backend.icp_edges import MODEL_NODE, IcpEdgeConfig, icp_edge, keyframe_cloud
from unpose_core.backend.residuals import plane_jacobians
from unpose_core.backend.rigid import pose_error
from unpose_core.backend.synthetic import (
    bumpy_blob,
    camera_pose,
    orbit_keyframes,
    render_real,
    render_virtual,
    textured_box,
    virtual_views,
    with_pose,
)

ON = IcpEdgeConfig(enabled=True)


def _moved(T: np.ndarray, rot_deg: float, trans_m: float, rng: np.random.Generator) -> np.ndarray:
    """``T_object_camera`` turned about the object's centre and shifted: what a tracking error looks like."""
    axis = rng.normal(size=3)
    R = cv2.Rodrigues(axis / np.linalg.norm(axis) * np.deg2rad(rot_deg))[0]
    d = rng.normal(size=3)
    D = np.eye(4)
    D[:3, :3], D[:3, 3] = R, d / np.linalg.norm(d) * trans_m
    return D @ T


def _rendered_pair(mesh, pose_a, pose_b):
    """Two rendered views and their keyframe clouds (both must have one)."""
    a, b = render_real(mesh, pose_a), render_real(mesh, pose_b)
    cloud_a, cloud_b = keyframe_cloud(a), keyframe_cloud(b)
    assert cloud_a is not None
    assert cloud_b is not None
    return a, b, cloud_a, cloud_b


def _errors(poses, gt, ids):
    e = np.array([pose_error(poses[i], gt[i]) for i in ids])
    return e[:, 0].mean(), e[:, 1].mean()


def _exp(xi: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(xi[:3])[0]
    T[:3, 3] = xi[3:]
    return T


def test_point_to_plane_jacobians_match_finite_differences() -> None:
    rng = np.random.default_rng(0)
    Ti, Tj = _moved(np.eye(4), 20, 0.1, rng), _moved(np.eye(4), 30, 0.2, rng)
    Xi, Xj = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    n = rng.normal(size=(5, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)

    def r(Ti, Tj):
        a = (Xi @ Ti[:3, :3].T + Ti[:3, 3]) - (Xj @ Tj[:3, :3].T + Tj[:3, 3])
        return np.einsum("mk,mk->m", n @ Ti[:3, :3].T, a)

    a = (Xi @ Ti[:3, :3].T + Ti[:3, 3]) - (Xj @ Tj[:3, :3].T + Tj[:3, 3])
    Ji, Jj = plane_jacobians(Ti[:3, :3], Tj[:3, :3], Xi, Xj, n, a)
    h = 1e-6
    for k in range(6):
        xi = np.zeros(6)
        xi[k] = h
        # GTSAM's Pose3 retract is T Exp(xi) with xi = (omega, v); to first order the same as this _exp
        num_i = (r(Ti @ _exp(xi), Tj) - r(Ti @ _exp(-xi), Tj)) / (2 * h)
        num_j = (r(Ti, Tj @ _exp(xi)) - r(Ti, Tj @ _exp(-xi))) / (2 * h)
        assert np.allclose(Ji[:, k], num_i, atol=1e-6)
        assert np.allclose(Jj[:, k], num_j, atol=1e-6)


def test_icp_edges_recover_a_perturbed_ring_of_keyframes_without_feature_matches() -> None:
    rng = np.random.default_rng(3)
    mesh = bumpy_blob(seed=2)
    # no feature edges at all: odometry to nobody, no loop detection; only ICP joins the views
    backend = BackendConfig(neighbours=0, icp=ON).setup()
    gt = {}
    keyframes = orbit_keyframes(mesh, 10, elevation_deg=(30.0, 40.0))  # 36 deg apart
    for k, kf in enumerate(keyframes):
        est = kf.T_object_camera if k == 0 else _moved(kf.T_object_camera, 3.0, 0.006, rng)
        update = backend.add_keyframe(with_pose(kf, est), detect_loops=False)
        gt[update.keyframe_id] = kf.T_object_camera
        assert not update.edges
        if k > 0:
            assert update.icp, f"keyframe {k} got no ICP edge"
            assert all(e.kind == "icp" and e.point_to_plane for e in update.icp)
    free = [i for i in gt if i != next(iter(gt))]
    before = _errors(backend.poses, gt, free)
    result = backend.optimize()
    after = _errors(result.poses, gt, free)
    assert not result.skipped
    assert after[0] < 0.3 * before[0]
    assert after[1] < 0.3 * before[1]
    # noise-free depth, yet each fit is only as good as 3 mm voxels and estimated normals allow
    assert after[0] < 5e-3
    assert after[1] < 1.0
    # the ring closes: the last view is joined to the first as well as to its predecessor
    last = max(gt)
    assert any({e.i, e.j} == {next(iter(gt)), last} for e in backend.graph.edges)


def test_without_icp_edges_the_same_ring_has_nothing_to_optimise() -> None:
    mesh = bumpy_blob(seed=2)
    backend = BackendConfig(neighbours=0, icp=IcpEdgeConfig(enabled=False)).setup()
    rng = np.random.default_rng(3)
    for k, kf in enumerate(orbit_keyframes(mesh, 4)):
        est = kf.T_object_camera if k == 0 else _moved(kf.T_object_camera, 3.0, 0.006, rng)
        assert not backend.add_keyframe(with_pose(kf, est), detect_loops=False).icp
    assert len(backend.optimize().skipped) == 3


def test_prior_views_anchor_a_real_keyframe_and_carry_their_certainty() -> None:
    rng = np.random.default_rng(4)
    mesh = bumpy_blob(seed=5)
    backend = BackendConfig(neighbours=0, fix_first_real=False, icp=ON).setup()
    views = virtual_views(mesh)
    half = np.full(views[0].depth.shape, 0.5, np.float32)
    views = [render_virtual(mesh, v.T_object_camera, certainty=half) for v in views]
    backend.add_virtual_keyframes(views)
    kf = render_real(mesh, camera_pose(20.0, 25.0, 0.4))
    update = backend.add_keyframe(with_pose(kf, _moved(kf.T_object_camera, 3.0, 0.006, rng)), detect_loops=False)
    assert update.icp
    for e in update.icp:
        assert backend.db[e.i].is_virtual
        assert np.allclose(e.certainty, 0.5)  # prior certainty 0.5 times 1 for the real view
    before = pose_error(backend.poses[update.keyframe_id], kf.T_object_camera)
    result = backend.optimize()
    after = pose_error(result.poses[update.keyframe_id], kf.T_object_camera)
    assert after[0] < 0.3 * before[0]
    assert after[1] < 0.3 * before[1]


def test_icp_edges_are_refused_for_gross_errors_and_degenerate_overlap() -> None:
    a, b, cloud_a, cloud_b = _rendered_pair(bumpy_blob(seed=6), camera_pose(0.0, 30.0, 0.4),
                                            camera_pose(30.0, 35.0, 0.42))
    good = icp_edge(0, cloud_a, a.T_object_camera, 1, cloud_b, b.T_object_camera)
    assert good.edge is not None, good.reason
    # the pairs are on the same surface: point-to-plane residuals at the true poses are tiny
    g = PoseGraph()
    g.add_node(0, a.T_object_camera, fixed=True)
    g.add_node(1, b.T_object_camera)
    g.add_edge(good.edge)
    assert g.optimize().initial_rmse_m < 1e-3  # normals estimated over 12 mm on a bumpy surface: 0.5 mm
    # 25 deg off: the fit does not come back to the truth, or moves too far to be believed
    off = _moved(b.T_object_camera, 25.0, 0.0, np.random.default_rng(1))
    bad = icp_edge(0, cloud_a, a.T_object_camera, 1, cloud_b, off)
    assert bad.edge is None
    # one face of a box seen head-on: a plane slides on a plane, the edge would constrain 3 of 6 directions
    face_a, face_b, fa, fb = _rendered_pair(textured_box(seed=6), camera_pose(0.0, 0.0, 0.12),
                                            camera_pose(3.0, 2.0, 0.12))
    flat = icp_edge(0, fa, face_a.T_object_camera, 1, fb, face_b.T_object_camera)
    assert flat.edge is None
    assert "degenerate" in flat.reason


def test_edge_arrays_must_agree() -> None:
    with pytest.raises(Exception, match="disagree"):
        Edge(0, 1, np.zeros((3, 3)), np.zeros((3, 3)), np.ones(3), np.ones(3), np.eye(4), normals_i=np.zeros((2, 3)))


def test_a_model_edge_pulls_a_misplaced_keyframe_onto_the_trusted_model_surface() -> None:
    mesh = bumpy_blob(seed=7)
    points, _ = mesh.sample_surface(20000, seed=1)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(20))
    normals = np.asarray(pc.normals)
    kf = render_real(mesh, camera_pose(40.0, 30.0, 0.4))
    placed = _moved(kf.T_object_camera, 3.0, 0.004, np.random.default_rng(2))
    before = pose_error(placed, kf.T_object_camera)

    def refined(weights):
        # the prior views only keep the keyframe from being the graph's anchor: no ICP edges to them
        backend = BackendConfig(neighbours=0, fix_first_real=False, icp=IcpEdgeConfig(enabled=True, neighbours=0)).setup()
        backend.add_virtual_keyframes(virtual_views(mesh))
        kid = backend.add_keyframe(with_pose(kf, placed), detect_loops=False).keyframe_id
        edge = backend.add_model_edge(kid, points, normals, weights)
        assert edge is not None
        assert edge.i == MODEL_NODE
        return pose_error(backend.optimize().poses[kid], kf.T_object_camera)

    after = refined(np.ones(len(points)))
    assert after[0] < 0.5 * before[0]
    assert after[1] < 0.5 * before[1]
    # where only the prior guessed the surface (trust below the graph's c_min), the model holds nothing
    untrusted = refined(np.full(len(points), 0.1))
    assert untrusted == pytest.approx(before)
