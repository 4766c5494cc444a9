"""The fast paths of tracking and registration give what the straightforward ones give.

- the closest-point table against an exact KD-tree;
- the compiled ICP kernel against its numpy fallback (same poses), and a batch against one pose at a time;
- the numpy z-buffer of small batches against the torch one (same scores);
- per-frame tracking cost, which the whole point of these paths is.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation
from test_tracking import mesh, model, pose_error, random_pose, view  # noqa: F401 - fixtures

from unpose_core.tracking import ObjectModel, TrackerConfig, icp_kernels, scoring
from unpose_core.tracking.closest_point import ClosestPointTable
from unpose_core.tracking.icp import IcpConfig, ModelIcp
from unpose_core.tracking.observation import observe
from unpose_core.tracking.scoring import score_poses

pytestmark = pytest.mark.usefixtures("single_torch_thread")


def perturbed(T: np.ndarray, seed: int, deg: float, m: float) -> np.ndarray:
    """``T`` turned by ``deg`` about a random axis through the object's origin and moved by ``m`` metres."""
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    direction = rng.normal(size=3)
    D = np.eye(4)
    D[:3, :3] = Rotation.from_rotvec(np.deg2rad(deg) * axis / np.linalg.norm(axis)).as_matrix()
    D[:3, 3] = m * direction / np.linalg.norm(direction)
    return T @ D


def test_closest_point_table_matches_a_kd_tree_within_a_cell(model: ObjectModel) -> None:  # noqa: F811
    table = ClosestPointTable(model.points, model.diameter)
    rng = np.random.default_rng(0)
    near = model.points[rng.integers(0, len(model.points), 4000)] + rng.normal(0.0, 0.004, (4000, 3))
    d, j = table.query(near)
    d_true, _ = cKDTree(model.points).query(near)
    assert np.all(j >= 0)
    assert np.allclose(d, np.linalg.norm(near - model.points[j], axis=1))  # the distance is to the point returned
    assert np.all(d >= d_true - 1e-12)
    assert np.all(d - d_true <= 2.0 * np.sqrt(3.0) * table.cell_m)  # at most about a cell farther
    assert np.median(d - d_true) < 0.1 * table.cell_m
    # Far away (outside the table) or beyond the limit: no correspondence.
    far_d, far_j = table.query(np.array([[5.0, 5.0, 5.0], near[0]]), max_distance=np.array([1.0]))
    assert far_j[0] == -1 and np.isinf(far_d[0]) and far_j[1] >= 0
    limited_d, limited_j = table.query(near, max_distance=0.001)
    assert np.all((limited_j == -1) == (d > 0.001)) and np.all(np.isinf(limited_d[d > 0.001]))


def test_compiled_and_numpy_icp_give_the_same_poses(mesh, model: ObjectModel,  # noqa: F811
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    if icp_kernels.backend() != "numba":
        pytest.skip("numba not installed")
    T = random_pose(3)
    frame, mask = view(mesh, T)
    obs = observe(frame, mask)
    starts = np.stack([perturbed(T, s, 8.0, 0.01) for s in range(6)])
    icp = ModelIcp(model, IcpConfig())
    compiled = icp.refine_many(obs.points, starts)
    monkeypatch.setenv("UNPOSE_KERNELS", "numpy")
    assert icp_kernels.backend() == "numpy"
    fallback = icp.refine_many(obs.points, starts)
    assert np.allclose(compiled.T_camera_object, fallback.T_camera_object, atol=1e-7)
    assert np.allclose(compiled.fitness, fallback.fitness)
    assert np.allclose(compiled.rmse, fallback.rmse, rtol=1e-6)
    for T_est in compiled.T_camera_object:  # and they are right: 8 deg / 1 cm starts converge
        mm, deg = pose_error(T_est, T)
        assert mm < 2.0 and deg < 1.0


def test_a_batch_refines_each_pose_as_alone(mesh, model: ObjectModel) -> None:  # noqa: F811
    T = random_pose(5)
    frame, mask = view(mesh, T)
    obs = observe(frame, mask)
    starts = np.stack([perturbed(T, s, 10.0, 0.015) for s in range(4)])
    icp = ModelIcp(model, IcpConfig())
    batch = icp.refine_many(obs.points, starts)
    for k, T0 in enumerate(starts):
        alone, fitness, _ = icp.refine(obs.points, T0)
        assert np.allclose(batch.T_camera_object[k], alone, atol=1e-9)
        assert batch.fitness[k] == pytest.approx(fitness)


def test_numpy_and_torch_zbuffers_score_alike(mesh, model: ObjectModel,  # noqa: F811
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    T = random_pose(7)
    frame, mask = view(mesh, T)
    obs = observe(frame, mask)
    poses = np.stack([T] + [perturbed(T, s, 15.0, 0.01) for s in range(5)])
    for fine in (False, True):
        monkeypatch.setattr(scoring, "NUMPY_MAX_POSES", 0)
        torch_scores = score_poses(model, poses, obs, fine=fine)
        monkeypatch.setattr(scoring, "NUMPY_MAX_POSES", 100)
        numpy_scores = score_poses(model, poses, obs, fine=fine)
        for a, b in zip((torch_scores.score, torch_scores.inlier_ratio, torch_scores.violation_ratio,
                         torch_scores.color_error, torch_scores.ranking),
                        (numpy_scores.score, numpy_scores.inlier_ratio, numpy_scores.violation_ratio,
                         numpy_scores.color_error, numpy_scores.ranking), strict=True):
            assert np.allclose(a, b, atol=1e-5)
        assert torch_scores.score[0] > torch_scores.score[1:].max()  # and the scores mean something


def test_tracking_a_frame_costs_milliseconds(mesh, model: ObjectModel) -> None:  # noqa: F811
    """A loose bound (a shared CI machine): the frame-to-frame path, not a registration, under 40 ms."""
    T = random_pose(9)
    tracker = TrackerConfig().setup(model)
    tracker.reset(T)
    frames = [view(mesh, perturbed(T, s, 1.0, 0.002)) for s in range(6)]
    tracker.track(*frames[0])  # compile / warm up
    times = []
    for frame, mask in frames[1:]:
        tracker.reset(tracker.T_camera_object)
        t0 = time.perf_counter()
        r = tracker.track(frame, mask)
        times.append(time.perf_counter() - t0)
        assert not r.registered
    assert np.median(times) < 0.04
