"""The embedded prior on synthetic single views of a box, a cylinder and an L-shaped block."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_prior_embedded_shapes import Scene, box_mesh, cylinder_mesh, l_shape_mesh, render_scene

from unpose_core.eval.metrics import reconstruction_score
from unpose_core.prior.embedded import EmbeddedPriorConfig
from unpose_core.prior.embedded.hypotheses import Hypothesis
from unpose_core.prior.embedded.observation import observe
from unpose_core.prior.embedded.raycast import render_orthographic
from unpose_core.prior.embedded.scoring import SilhouetteTest, score_hypothesis
from unpose_core.prior.errors import PriorError
from unpose_core.prior.interface import (
    VIEW_SIZE_PX,
    WONDER3D_AZIMUTHS_DEG,
    PriorInput,
    PriorViewsResult,
    view_poses,
)

CFG = EmbeddedPriorConfig()


@pytest.fixture(scope="module")
def box_scene() -> Scene:
    return render_scene(box_mesh(), (0.45, 0.12, 0.25))


@pytest.fixture(scope="module")
def cylinder_scene() -> Scene:
    return render_scene(cylinder_mesh(), (0.5, 0.05, 0.12))


@pytest.fixture(scope="module")
def box_views(box_scene: Scene) -> PriorViewsResult:
    return CFG.setup().generate(box_scene.inp)


@pytest.mark.parametrize("shape", ["box", "cylinder"])
def test_completion_is_closer_to_the_surface_than_the_observation(shape: str, request: pytest.FixtureRequest) -> None:
    scene: Scene = request.getfixturevalue(f"{shape}_scene")
    comp = CFG.setup().complete(scene.inp)
    gt = scene.gt_points()
    observed = reconstruction_score(comp.observed.points, gt)
    completed = reconstruction_score(comp.best.points, gt)
    assert completed.chamfer_mm < 0.6 * observed.chamfer_mm, (comp.best.name, observed, completed)
    assert completed.fscore > observed.fscore


def test_free_space_rejects_points_in_front_of_the_observed_surface(box_scene: Scene) -> None:
    obs = observe(box_scene.inp, CFG.observation, seed=0)
    test = SilhouetteTest(obs, CFG.scoring)
    towards = obs.points - 0.03 * obs.ray  # 3 cm towards the camera: the camera saw past them
    behind = obs.points + 0.03 * obs.ray  # 3 cm behind the surface: occluded, consistent
    assert test.violations(towards).mean() > 0.9
    assert test.violations(behind).mean() < 0.05
    lateral = obs.points + np.array([0.15, 0.0, 0.0])  # beside the object, in front of the table
    assert test.violations(lateral).mean() > 0.9

    def hypothesis(generated: np.ndarray) -> Hypothesis:
        pts = np.concatenate([obs.points, generated])
        observed = np.arange(len(pts)) < len(obs.points)
        return Hypothesis("test", "mirror", pts, np.zeros((len(pts), 3), np.uint8), observed)

    lateral_extent = max(obs.lateral_extents)
    bad, carved = score_hypothesis(hypothesis(towards), test, lateral_extent)
    good, _ = score_hypothesis(hypothesis(behind), test, lateral_extent)
    assert bad.violation > 0.9 > CFG.scoring.max_violation > good.violation
    assert bad.score > good.score
    assert len(carved.points) < len(obs.points) + 0.1 * len(towards)  # carving drops the violators


def test_views_have_the_wonder3d_camera_set(box_views: PriorViewsResult) -> None:
    assert tuple(v.azimuth_deg for v in box_views.views) == WONDER3D_AZIMUTHS_DEG
    assert box_views.metric
    poses = view_poses(box_views.center_input)
    for v, T in zip(box_views.views, poses, strict=True):
        assert v.color.shape == (VIEW_SIZE_PX, VIEW_SIZE_PX, 3)
        assert v.color.dtype == np.uint8
        assert v.depth is not None
        assert v.depth.dtype == np.float32
        assert v.variance.dtype == np.float32
        assert (v.variance >= 0).all()
        assert v.mask.sum() > 1000
        np.testing.assert_allclose(v.T_input_view, T)
        R = v.T_input_view[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
        assert np.linalg.det(R) == pytest.approx(1.0)
        # the view axis passes through the object centre
        c_view = np.linalg.inv(v.T_input_view) @ np.append(box_views.center_input, 1.0)
        np.testing.assert_allclose(c_view[:2], 0.0, atol=1e-9)


def test_view_poses_turn_towards_the_input_cameras_right() -> None:
    c = np.array([0.0, 0.0, 0.5])
    poses = view_poses(c)
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-12)  # view 0 = the input camera's centre and axes
    right = poses[WONDER3D_AZIMUTHS_DEG.index(90.0)]
    np.testing.assert_allclose(right[:3, 3], [*c[:1] + 0.5, *c[1:]], atol=1e-12)  # camera at the input's +x side
    np.testing.assert_allclose(right[:3, 2], [-1.0, 0.0, 0.0], atol=1e-12)  # looking back along -x
    back = poses[WONDER3D_AZIMUTHS_DEG.index(180.0)]
    np.testing.assert_allclose(back[:3, 3], [0.0, 0.0, 1.0], atol=1e-12)


def test_view_poses_match_the_wonder3d_backend_convention() -> None:
    cameras = pytest.importorskip("unpose_core.prior.wonder3d.cameras")
    c = np.array([0.0, 0.0, 1.3])
    np.testing.assert_allclose(view_poses(c), cameras.view_poses(WONDER3D_AZIMUTHS_DEG, 1.3), atol=1e-9)


@pytest.fixture(scope="module")
def l_scene_views() -> tuple[Scene, PriorViewsResult]:
    scene = render_scene(l_shape_mesh(), (0.42, -0.2, 0.3))
    return scene, CFG.setup().generate(scene.inp)


def test_points_seen_in_view_0_reproject_consistently_into_view_90(
        l_scene_views: tuple[Scene, PriorViewsResult]) -> None:
    _, res = l_scene_views
    v0, v90 = res.view(0.0), res.view(90.0)
    assert v0.observed is not None
    sel = v0.observed & v0.valid()
    p_input = v0.points_view()[sel] @ v0.T_input_view[:3, :3].T + v0.T_input_view[:3, 3]
    T_90_input = np.linalg.inv(v90.T_input_view)
    uv, z = v90.camera.project(p_input @ T_90_input[:3, :3].T + T_90_input[:3, 3])
    ui = np.rint(uv).astype(int)
    inside = (ui >= 0).all(axis=1) & (ui < VIEW_SIZE_PX).all(axis=1)
    assert inside.mean() > 0.99
    ui = ui[inside]
    assert v90.mask[ui[:, 1], ui[:, 0]].mean() > 0.95
    assert v90.depth is not None
    # the surface that view 90 shows there is the point itself or something in front of it
    tol = 4 * v90.camera.pixel_size + 0.003
    assert (v90.depth[ui[:, 1], ui[:, 0]] <= z[inside] + tol).mean() > 0.95


def test_views_agree_with_the_true_shape_seen_with_their_poses(l_scene_views: tuple[Scene, PriorViewsResult]) -> None:
    scene, res = l_scene_views
    for v in res.views:
        gt = render_orthographic(scene.mesh, np.linalg.inv(v.T_input_view) @ scene.T_camera_object, v.camera)
        iou = (v.mask & gt.mask).sum() / (v.mask | gt.mask).sum()
        if v.azimuth_deg == 0.0:
            assert iou > 0.9
            both = v.valid() & gt.mask
            assert v.depth is not None
            assert float(np.median(np.abs(v.depth[both] - gt.depth[both]))) < 0.003
        else:
            assert iou > 0.5, v.azimuth_deg


def test_variance_is_low_on_the_visible_side_and_higher_on_back_views(box_views: PriorViewsResult) -> None:
    front, back = box_views.view(0.0), box_views.view(180.0)
    assert front.observed is not None
    seen = front.observed & front.mask
    assert seen.sum() > 0.5 * front.mask.sum()
    assert float(np.median(front.variance[seen])) < 0.002 ** 2  # sensor noise level: (2 mm)^2
    assert float(np.median(back.variance[back.mask])) > 4 * float(np.median(front.variance[front.mask]))
    assert float(np.mean(back.variance[back.mask])) > float(np.mean(front.variance[front.mask]))
    side = box_views.view(90.0)
    assert float(np.median(side.variance[side.mask])) > float(np.median(front.variance[front.mask]))


def test_generate_is_deterministic_and_fast(box_scene: Scene, box_views: PriorViewsResult) -> None:
    again = CFG.setup().generate(box_scene.inp)
    for a, b in zip(box_views.views, again.views, strict=True):
        assert a.depth is not None
        assert b.depth is not None
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_array_equal(a.variance, b.variance)
        np.testing.assert_array_equal(a.color, b.color)
    assert again.seconds < 6.0  # < 2 s on an idle core; generous for a loaded CI machine


def test_too_few_masked_depth_pixels_raise() -> None:
    inp = PriorInput(np.zeros((480, 640, 3), np.uint8), np.zeros((480, 640), np.float32),
                     np.zeros((480, 640), bool), render_scene(box_mesh(), (0.5, 0, 0.2), table=False).inp.intrinsics)
    with pytest.raises(PriorError, match="masked pixels"):
        CFG.setup().generate(inp)


def test_azimuth_lookup_wraps_around(box_views: PriorViewsResult) -> None:
    assert box_views.view(-45.0).azimuth_deg == 315.0
    assert math.isclose(box_views.view(359.0).azimuth_deg, 0.0)
