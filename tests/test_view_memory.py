"""Remembered views: a camera back at a view it tracked before gets its object without a registration."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_tracking import pose_error, random_pose, view

from unpose_core.tracking import ObjectModel, TrackerConfig, TrackingState
from unpose_core.tracking.observation import observe
from unpose_core.tracking.view_memory import ViewMemory

pytestmark = pytest.mark.usefixtures("single_torch_thread")


@pytest.fixture(scope="module")
def mesh():
    from test_prior_embedded_shapes import l_shape_mesh  # noqa: PLC0415

    return l_shape_mesh()


@pytest.fixture(scope="module")
def model(mesh) -> ObjectModel:
    pts, cols = mesh.sample_surface(30_000, seed=0)
    return ObjectModel.from_points(pts, cols)


def _turn(deg: tuple[float, float, float], shift: tuple[float, float, float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", deg, degrees=True).as_matrix()
    T[:3, 3] = shift
    return T


def _scan(tracker, mesh, T0: np.ndarray, frames: int = 14) -> np.ndarray:
    """Track a camera pass that ends about 50 deg and 4 cm from where it started; the last true pose."""
    spin, shift = _turn((3.0, 2.5, 1.0), (0, 0, 0)), _turn((0, 0, 0), (0.003, -0.002, 0.001))
    tracker.reset(T0)
    T = T0
    for _ in range(frames):
        T = shift @ T @ spin
        frame, mask = view(mesh, T)
        assert tracker.track(frame, mask).state == TrackingState.OK
    return T


def test_the_camera_back_at_its_first_view_is_recalled_without_a_registration(mesh, model) -> None:
    tracker = TrackerConfig().setup(model)
    T0 = random_pose(5)
    T_end = _scan(tracker, mesh, T0)
    assert pose_error(T_end, T0)[1] > 40.0  # far beyond what frame-to-frame ICP bridges
    assert len(tracker.views) >= 2
    # The pass starts again (a bag looped, an arm back at its home pose), the object shifted 1 cm.
    T_back = _turn((0, 0, 0), (0.01, 0.0, 0.0)) @ T0
    frame, mask = view(mesh, T_back)
    before = tracker.registrations
    t0 = time.perf_counter()
    r = tracker.track(frame, mask)
    seconds = time.perf_counter() - t0
    assert r.state == TrackingState.OK
    assert tracker.recalls == 1
    assert tracker.registrations == before  # no global registration ran
    dt, dr = pose_error(r.T_camera_object, T_back)
    assert dt < 5.0
    assert dr < 5.0
    assert seconds < 0.5  # ICP from a dozen poses, not 252 hypotheses (about 0.05 s here)

    # Without the memory the same frame takes a registration.
    plain = replace(TrackerConfig(), recall_views=0).setup(model)
    _scan(plain, mesh, T0)
    r = plain.track(frame, mask)
    assert r.registered
    assert plain.recalls == 0


def test_per_frame_registration_and_a_fresh_start_use_no_remembered_view(mesh, model) -> None:
    tracker = replace(TrackerConfig(), guided=None).setup(model)  # a bad guess goes straight to registration
    T0 = random_pose(5)
    _scan(tracker, mesh, T0)
    frame, mask = view(mesh, T0)
    r = tracker.register(frame, mask)  # per-frame estimation: the model alone
    assert r.registered
    assert tracker.recalls == 0
    # With an independent guess (odometry, TF) a loss goes to registration, whose answer the backend's
    # verification compares with the guess; a recalled pose would skip that veto.
    far = T0.copy()
    far[:3, 3] += [0.1, 0.0, 0.0]  # 10 cm off: farther than ICP reaches
    r = tracker.track(frame, mask, guess=far)
    assert r.registered
    assert tracker.recalls == 0
    tracker.reset()  # tracking starts from nothing
    assert len(tracker.views) == 0


def test_a_repeated_view_adds_nothing_and_the_oldest_goes_when_full() -> None:
    memory = ViewMemory(capacity=3, distinct_deg=20.0, distinct_m=0.05)
    views = [_turn((0, 0, 30.0 * k), (0, 0, 0.5)) for k in range(4)]
    memory.remember(views[0], np.zeros(3))
    memory.remember(_turn((0, 0, 5.0), (0.01, 0, 0.5)), np.ones(3))  # the same view, 5 deg and 1 cm on
    assert len(memory) == 1
    assert np.allclose(memory.views[0].centroid, 0.0)  # the first stays: the memory does not slide
    for T in views[1:]:
        memory.remember(T, np.zeros(3))
    assert len(memory) == 3
    assert all(not np.allclose(v.T_camera_object, views[0]) for v in memory.views)  # the oldest went
    starts = memory.candidates(np.array([0.0, 0.0, 0.1]))
    assert starts.shape == (6, 4, 4)
    assert np.allclose(starts[3:, :3, 3] - starts[:3, :3, 3], [0.0, 0.0, 0.1])  # moved by the centroid's shift


def test_reframing_moves_every_view_into_the_new_object_frame() -> None:
    memory = ViewMemory(capacity=4, distinct_deg=20.0, distinct_m=0.05)
    T = _turn((10.0, 0, 0), (0.0, 0.0, 0.5))
    memory.remember(T, np.zeros(3))
    D = _turn((0, 0, 90.0), (0.02, 0.0, 0.0))  # T_old_new
    memory.reframe(D)
    assert np.allclose(memory.views[0].T_camera_object, T @ D)


def test_a_fit_that_turned_onto_another_remembered_view_is_recalled(mesh, model) -> None:
    # After a camera jump back to its first view, ICP from the last view before the jump can turn onto the
    # first view's pose while the first view's own start misses; that fit lies at a remembered view.
    T0 = random_pose(5)
    frame, mask = view(mesh, T0)
    centroid = observe(frame, mask, min_pixels=50).points.mean(axis=0)
    seen_here = _turn((0, 0, 0), (0.15, 0.0, 0.0)) @ T0  # this view, remembered 15 cm off: ICP from it misses
    turned = T0 @ _turn((45.0, 0, 0), (0, 0, 0))  # 45 deg round: ICP from it lands on T0
    tracker = TrackerConfig().setup(model)
    tracker.views.remember(seen_here, centroid)
    tracker.views.remember(turned, centroid)
    r = tracker.register(frame, mask, recall=True)
    assert tracker.recalls == 1
    assert tracker.registrations == 0
    dt, dr = pose_error(r.T_camera_object, T0)
    assert dt < 2.0
    assert dr < 2.0

    # The same fit with no remembered view near it turned out of the cone: another solution, not a recall.
    alone = TrackerConfig().setup(model)
    alone.views.remember(turned, centroid)
    alone.register(frame, mask, recall=True)
    assert alone.recalls == 0
    assert alone.registrations == 1


def test_nearest_gives_each_pose_the_closest_remembered_rotation() -> None:
    memory = ViewMemory(capacity=4, distinct_deg=20.0, distinct_m=0.05)
    for deg in (0.0, 40.0, 90.0):
        memory.remember(_turn((0, 0, deg), (0, 0, 0.5)), np.zeros(3))
    turn, index = memory.nearest(np.stack([_turn((0, 0, 85.0), (0.3, 0, 0)), _turn((0, 0, 15.0), (0, 0, 0))]))
    assert np.allclose(turn, [5.0, 15.0])
    assert list(index) == [2, 0]
