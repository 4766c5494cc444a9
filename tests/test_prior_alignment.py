"""Metric alignment of prior views: scale/offset recovery, rejection of garbage, virtual keyframes."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from test_prior_embedded_shapes import Scene, box_mesh, cylinder_mesh, render_scene

from unpose_core.prior.alignment import AlignmentConfig, align_prior, assemble_cloud, certainty
from unpose_core.prior.embedded import EmbeddedPriorConfig
from unpose_core.prior.embedded.raycast import render_orthographic
from unpose_core.prior.interface import OrthographicCamera, PriorView, PriorViewsResult, view_poses


def clean_prior(scene: Scene) -> PriorViewsResult:
    """The true shape rendered into the six views: a perfect metric prior."""
    centre = scene.T_camera_object[:3, 3]
    cam = OrthographicCamera(0.25)
    views = []
    for az, T in zip((0.0, 45.0, 90.0, 180.0, 270.0, 315.0), view_poses(centre), strict=True):
        gt = render_orthographic(scene.mesh, np.linalg.inv(T) @ scene.T_camera_object, cam)
        views.append(PriorView(az, gt.color, gt.mask, gt.depth, np.zeros_like(gt.depth), T, cam))
    return PriorViewsResult(tuple(views), centre, metric=True, seconds=0.0)


def similar(result: PriorViewsResult, s: float, t: np.ndarray, metric: bool = False) -> PriorViewsResult:
    """The prior with its geometry mapped by ``p -> s p + t`` (what a non-metric backend might give)."""
    views = []
    for v in result.views:
        T = v.T_input_view.copy()
        T[:3, 3] = s * T[:3, 3] + t
        assert v.depth is not None
        views.append(replace(v, depth=(v.depth * s).astype(np.float32), T_input_view=T, camera=v.camera.scaled(s),
                             variance=(v.variance * s * s).astype(np.float32)))
    return replace(result, views=tuple(views), center_input=s * result.center_input + t, metric=metric)


@pytest.fixture(scope="module")
def box_scene() -> Scene:
    return render_scene(box_mesh(), (0.42, 0.15, 0.28))


@pytest.mark.parametrize(("s", "t"), [(0.5, (0.01, -0.02, 0.03)), (2.0, (-0.05, 0.02, 0.1))])
def test_alignment_recovers_a_known_scale_and_offset(box_scene: Scene, s: float, t: tuple[float, ...]) -> None:
    truth = clean_prior(box_scene)
    moved = similar(truth, s, np.asarray(t))
    al = align_prior(moved, box_scene.observed_points())
    assert al.ok, al.reason
    assert al.scale * s == pytest.approx(1.0, abs=0.02)  # within 2 %
    # the offset, where it matters: the moved object centre goes back within 2 mm
    centre = al.T_input_prior[:3, :3] @ moved.center_input + al.T_input_prior[:3, 3]
    assert np.linalg.norm(centre - truth.center_input) < 0.002
    true_pts, _ = assemble_cloud(truth.views)
    err = np.linalg.norm(al.points_input - true_pts, axis=1)
    assert float(err.mean()) < 0.002
    assert al.keyframes[0].depth == pytest.approx(truth.views[0].depth, abs=0.003)


def test_alignment_of_a_cylinder_is_right_up_to_its_symmetry() -> None:
    scene = render_scene(cylinder_mesh(), (0.5, 0.05, 0.1))
    truth = clean_prior(scene)
    al = align_prior(similar(truth, 0.5, np.array([0.02, 0.0, -0.03])), scene.observed_points())
    assert al.ok, al.reason
    assert al.scale * 0.5 == pytest.approx(1.0, abs=0.02)
    true_pts, _ = assemble_cloud(truth.views)
    assert float(np.linalg.norm(al.points_input - true_pts, axis=1).mean()) < 0.003


def test_alignment_flags_a_garbage_prior(box_scene: Scene) -> None:
    truth = clean_prior(box_scene)
    rng = np.random.default_rng(0)
    views = []
    for v in truth.views:
        depth = rng.uniform(0.2, 0.9, v.depth.shape).astype(np.float32) if v.depth is not None else None
        views.append(replace(v, depth=depth, mask=rng.random(v.mask.shape) < 0.1))
    garbage = replace(truth, views=tuple(views), metric=False)
    al = align_prior(garbage, box_scene.observed_points())
    assert not al.ok
    assert "fitness" in al.reason or "covers" in al.reason
    assert al.keyframes == ()


def test_a_metric_prior_at_the_wrong_scale_is_rejected(box_scene: Scene) -> None:
    wrong = similar(clean_prior(box_scene), 1.8, np.zeros(3), metric=True)
    al = align_prior(wrong, box_scene.observed_points())
    assert not al.ok


def test_embedded_prior_aligns_as_it_is(box_scene: Scene) -> None:
    res = EmbeddedPriorConfig().setup().generate(box_scene.inp)
    al = align_prior(res, box_scene.observed_points(), first_keyframe_id=7)
    assert al.ok, al.reason
    assert al.scale == pytest.approx(1.0)
    np.testing.assert_allclose(al.T_input_prior, np.eye(4), atol=1e-12)
    assert [k.keyframe_id for k in al.keyframes] == list(range(7, 13))
    for kf, v in zip(al.keyframes, res.views, strict=True):
        np.testing.assert_allclose(kf.T_input_view, v.T_input_view, atol=1e-12)
        np.testing.assert_allclose(al.T_input_object @ kf.T_object_camera, kf.T_input_view, atol=1e-12)
        assert kf.intrinsics.fx == pytest.approx(1.0 / kf.camera.pixel_size)
        assert kf.is_virtual
        assert kf.orthographic
        assert kf.certainty.dtype == np.float32
        assert ((kf.certainty >= 0) & (kf.certainty <= 1)).all()
    np.testing.assert_allclose(al.T_input_object[:3, 3], res.center_input)
    front, back = al.keyframes[0], al.keyframes[3]
    assert float(np.median(front.certainty[front.mask])) > float(np.median(back.certainty[back.mask]))


def test_certainty_is_one_without_variance_and_falls_with_it() -> None:
    cfg = AlignmentConfig(certainty_sigma_m=0.01)
    var = np.array([0.0, 1e-6, 1e-4, 1e-2], dtype=np.float32)
    c = certainty(var, cfg)
    assert c[0] == 1.0
    assert (np.diff(c) < 0).all()
    assert c[2] == pytest.approx(np.exp(-1.0))  # Var = certainty_sigma_m^2 gives 1/e
    with_color = certainty(var, AlignmentConfig(color_certainty_sigma=0.1), np.full(4, 0.01, np.float32))
    assert (with_color < certainty(var, AlignmentConfig())).all()
