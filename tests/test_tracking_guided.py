"""A view placed from an independent guess: its rotation as a prior, its position from the cloud."""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_tracking import mesh, model, pose_error, random_pose, view  # noqa: F401  (fixtures)

from unpose_core.tracking import ObjectModel, TrackerConfig, TrackingState, observe
from unpose_core.tracking.guided import GuidedFitConfig, fit_near_guess
from unpose_core.tracking.icp import ModelIcp

if TYPE_CHECKING:
    from unpose_core.sim.mesh import TexturedMesh

pytestmark = pytest.mark.usefixtures("single_torch_thread")


def drifted(T: np.ndarray, shift_m: tuple[float, float, float], turn_deg: float, seed: int = 0) -> np.ndarray:
    """``T`` moved by ``shift_m`` and turned by ``turn_deg`` about a random axis through the camera."""
    axis = np.random.default_rng(seed).normal(size=3)
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(np.deg2rad(turn_deg) * axis / np.linalg.norm(axis)).as_matrix()
    out[:3, 3] = shift_m
    return out @ T


def test_the_fit_corrects_the_guess_position_and_keeps_its_rotation(mesh: TexturedMesh,  # noqa: F811
                                                                    model: ObjectModel) -> None:  # noqa: F811
    T_true = random_pose(3)
    frame, mask = view(mesh, T_true)
    obs = observe(frame, mask, max_points=3000)
    guess = drifted(T_true, (0.04, -0.02, 0.03), 2.0)
    assert pose_error(guess, T_true)[0] > 40.0

    fixed = fit_near_guess(ModelIcp(model), obs.points, guess, GuidedFitConfig(rotation_sigma_deg=0.0))
    assert np.allclose(fixed[:3, :3], guess[:3, :3])  # rotation held
    assert pose_error(fixed, T_true)[0] < 10.0  # the 5.4 cm offset is gone, but for what the 2 deg leave

    free = fit_near_guess(ModelIcp(model), obs.points, guess, GuidedFitConfig(rotation_sigma_deg=3.0))
    t_mm, r_deg = pose_error(free, T_true)
    assert t_mm < 4.0
    assert r_deg < 1.0  # an L-shape constrains its rotation: the data pulls the guess's 2 deg back


def test_the_prior_holds_a_rotation_the_surface_does_not_constrain() -> None:
    """A sphere's spin is free: the fit keeps the guess's rotation (free ICP would keep whatever it slides to)."""
    pts = Rotation.random(4000, random_state=1).apply([0.04, 0.0, 0.0])
    sphere = ObjectModel.from_points(pts, np.full((len(pts), 3), 128, np.uint8))
    T_true = np.eye(4)
    T_true[:3, 3] = [0.02, -0.01, 0.5]
    obs_pts = pts[pts[:, 2] < 0] @ T_true[:3, :3].T + T_true[:3, 3]  # the camera-facing half
    guess = drifted(T_true, (0.03, 0.0, 0.02), 20.0, seed=2)
    T = fit_near_guess(ModelIcp(sphere), obs_pts, guess, GuidedFitConfig(rotation_sigma_deg=3.0))
    assert pose_error(T, guess)[1] < 0.5
    assert np.linalg.norm(T[:3, :3] @ [0, 0, 0] + T[:3, 3] - T_true[:3, 3]) < 0.003  # centre found


def test_the_tracker_places_a_view_from_a_drifted_guess(mesh: TexturedMesh, model: ObjectModel) -> None:  # noqa: F811
    tracker = TrackerConfig().setup(model)
    T_true = random_pose(5)
    frame, mask = view(mesh, T_true)
    guess = drifted(T_true, (-0.05, 0.03, 0.04), 3.0, seed=4)
    result = tracker.track(frame, mask, guess=guess)
    assert result.state == TrackingState.OK
    assert not result.registered  # placed from the guess, not by a global search
    t_mm, r_deg = pose_error(result.T_camera_object, T_true)
    assert t_mm < 5.0 and r_deg < 1.5

    # Without the guided fit, ICP from a guess 7 cm off is not healthy, and global registration runs.
    plain = TrackerConfig(guided=None).setup(model)
    assert plain.track(frame, mask, guess=guess).registered


@pytest.mark.parametrize("seed", [5, 7])
def test_a_guess_held_as_far_as_it_may_be_off_keeps_a_distorted_model_from_turning_the_view(
        mesh: TexturedMesh, seed: int) -> None:  # noqa: F811
    """A young model whose shape is off lets ICP turn a view by degrees; the guess's rotation, held as a prior
    as wide as its expected error, keeps the view where the guess says (LM-O: references 4-8 deg off from
    odometry 1-2 deg off, and the model fused from them turned as a whole)."""
    pts, cols = mesh.sample_surface(30_000, seed=0)
    sheared = ObjectModel.from_points(pts + np.outer(pts[:, 0], [0.0, 0.08, 0.0]), cols)  # one arm bent 4.6 deg
    T_true = random_pose(seed)
    frame, mask = view(mesh, T_true)
    guess = drifted(T_true, (0.004, -0.003, 0.002), 0.0, seed=seed)  # the guess's rotation is right

    free = TrackerConfig().setup(sheared).track(frame, mask, guess=guess)
    assert free.state == TrackingState.OK
    assert pose_error(free.T_camera_object, T_true)[1] > 3.5  # ICP followed the bent arm

    tracker = TrackerConfig().setup(sheared)
    held = tracker.track(frame, mask, guess=guess, guess_rotation_sigma_deg=0.5)
    assert held.state == TrackingState.OK
    t_mm, r_deg = pose_error(held.T_camera_object, T_true)
    assert r_deg < 1.0 and t_mm < 3.0
    np.testing.assert_array_equal(tracker.T_camera_object, held.T_camera_object)  # tracking goes on from it
    assert held.inlier_ratio != free.inlier_ratio  # the health reported is the held pose's

    # A guess that may be far off leaves ICP's rotation as it was; 0 is held at the configured floor.
    loose = TrackerConfig().setup(sheared).track(frame, mask, guess=guess, guess_rotation_sigma_deg=20.0)
    assert pose_error(loose.T_camera_object, T_true)[1] > 3.5
    floor = TrackerConfig().setup(sheared).track(frame, mask, guess=guess, guess_rotation_sigma_deg=0.0)
    np.testing.assert_allclose(floor.T_camera_object, held.T_camera_object, atol=1e-9)
    capped = TrackerConfig(max_held_guess_sigma_deg=0.4).setup(sheared)  # a guess stated worse than this: not held
    np.testing.assert_allclose(capped.track(frame, mask, guess=guess, guess_rotation_sigma_deg=0.5).T_camera_object,
                               free.T_camera_object)


def test_a_pose_the_view_places_far_from_a_wrong_guess_is_not_dragged_back_to_it(mesh: TexturedMesh,  # noqa: F811
                                                                                  model: ObjectModel) -> None:  # noqa: F811
    T_true = random_pose(5)
    frame, mask = view(mesh, T_true)
    guess = drifted(T_true, (0.05, 0.03, 0.04), 40.0, seed=5)  # a guess 40 deg and 7 cm off
    free = TrackerConfig().setup(model).track(frame, mask, guess=guess)
    assert pose_error(free.T_camera_object, T_true)[1] < 2.0  # the guided fit found the view
    held = TrackerConfig().setup(model).track(frame, mask, guess=guess, guess_rotation_sigma_deg=0.5)
    np.testing.assert_allclose(held.T_camera_object, free.T_camera_object)  # held near the guess: not healthy


def test_a_guess_icp_can_refine_costs_no_guided_fit_and_only_one_it_cannot_is_fitted(
        mesh: TexturedMesh, model: ObjectModel, monkeypatch: pytest.MonkeyPatch) -> None:  # noqa: F811
    """Tracking with a good TF guess every frame costs ICP's milliseconds, not a guided fit per frame."""
    import unpose_core.tracking.tracker as tracker_module  # noqa: PLC0415

    fits = []

    def counted(*args: object, **kwargs: object) -> np.ndarray:
        fits.append(1)
        return fit_near_guess(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(tracker_module, "fit_near_guess", counted)
    tracker = TrackerConfig().setup(model)
    T0 = random_pose(6)
    for k in range(3):  # guesses 3 mm and 1 deg off: ICP refines them
        T = drifted(T0, (0.002 * k, 0.0, 0.0), 0.5 * k, seed=7)
        frame, mask = view(mesh, T)
        result = tracker.track(frame, mask, guess=drifted(T, (0.003, 0.0, 0.0), 1.0, seed=k))
        assert result.state == TrackingState.OK
        assert pose_error(result.T_camera_object, T)[0] < 3.0
    assert not fits
    tracker.track(frame, mask, guess=drifted(T, (0.05, 0.03, 0.04), 3.0))  # 7 cm off: ICP is not healthy
    assert len(fits) == 1

    # guided_from_both fits from the cloud's centroid and from the guess's translation, and still places it.
    both = replace(TrackerConfig(), guided_from_both=True).setup(model)
    result = both.track(frame, mask, guess=drifted(T, (0.05, 0.03, 0.04), 3.0))
    assert len(fits) == 3
    assert result.state == TrackingState.OK and not result.registered
    assert pose_error(result.T_camera_object, T)[0] < 5.0


@pytest.mark.parametrize("seed", [3, 4])
def test_a_fit_from_the_guess_translation_places_a_half_hidden_view_the_centroid_start_misses(
        mesh: TexturedMesh, model: ObjectModel, seed: int) -> None:  # noqa: F811
    """Half the object hidden: the seen half's centroid is far from the model's camera-facing centroid.

    The same happens to a young model whose guessed hidden side faces a new camera (LM-O ape references
    placed 25-27 mm off from guesses 10-15 mm off); with guided_from_both the tracker fits from both starts.
    """
    T_true = random_pose(seed)
    frame, mask = view(mesh, T_true)
    columns = np.nonzero(mask.any(axis=0))[0]
    half = mask.copy()
    half[:, : (columns.min() + columns.max()) // 2] = False  # an occluder over the left half
    obs = observe(frame, half, max_points=3000)
    guess = drifted(T_true, (0.008, -0.005, 0.006), 2.0, seed=seed)
    icp = ModelIcp(model)
    assert pose_error(fit_near_guess(icp, obs.points, guess), T_true)[0] > 30.0  # the centroid start
    t_mm, r_deg = pose_error(fit_near_guess(icp, obs.points, guess, from_cloud=False), T_true)
    assert t_mm < 3.0
    assert r_deg < 1.0


def test_fit_position_moves_the_model_onto_the_view_with_the_rotation_held(mesh: TexturedMesh,  # noqa: F811
                                                                           model: ObjectModel) -> None:  # noqa: F811
    tracker = TrackerConfig().setup(model)
    T_true = random_pose(7)
    frame, mask = view(mesh, T_true)
    start = drifted(T_true, (0.008, -0.006, 0.01), 1.5, seed=3)
    result = tracker.fit_position(frame, mask, start)
    assert result.state == TrackingState.OK
    assert np.allclose(result.T_camera_object[:3, :3], start[:3, :3])  # the rotation is not refitted
    assert pose_error(result.T_camera_object, T_true)[0] < 0.4 * pose_error(start, T_true)[0]
    assert tracker.state == TrackingState.UNINITIALIZED  # nothing kept: it is a check, not tracking

    turned = drifted(T_true, (0.0, 0.0, 0.0), 60.0, seed=3)  # no position makes a wrong rotation fit
    assert tracker.fit_position(frame, mask, turned).state == TrackingState.LOST
