"""Multi-view consistency: floaters hidden inside the object go, the far side stays; real views supersede the prior."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_gaussians_field import RADIUS
from test_gaussians_mapping import keyframe

from unpose_core.gaussians import GaussianField, MappingConfig
from unpose_core.gaussians.consistency import (
    ConsistencyRule,
    consistency_pass,
    hidden_inside,
    supersede_prior,
    superseded_pixels,
)

pytestmark = pytest.mark.usefixtures("single_torch_thread")

# Views of the sphere from the +x side (azimuth -30..30 deg): its -x half is never seen.
REAL = [keyframe(az, el) for az, el in ((0.0, 10.0), (-30.0, 20.0), (30.0, 20.0), (0.0, 45.0))]
# Views all around (elevation 10 deg and above): only the bottom is never seen.
AROUND = [keyframe(az, el) for az, el in ((0.0, 10.0), (90.0, 10.0), (180.0, 10.0), (270.0, 10.0), (30.0, 50.0),
                                          (-30.0, 30.0))]
FACING = np.array([1.0, 0.0, 0.3]) / np.linalg.norm([1.0, 0.0, 0.3])
"""A direction from the centre every real view sees the surface along."""


def test_a_floater_just_inside_the_seen_surface_is_hidden_but_surface_and_unseen_parts_are_not() -> None:
    rule = ConsistencyRule()
    points = np.stack([
        FACING * RADIUS,  # on the measured surface
        FACING * (RADIUS - 0.002),  # within tolerance of it (noise, a radius)
        FACING * (RADIUS - 0.010),  # 1 cm inside, behind the surface in every view, enclosed: a floater
        np.array([0.0, 0.0, -RADIUS]),  # the bottom: seen by no view, far from the measured surface
        np.zeros(3),  # the centre: 6 cm from any measured point, may be unseen geometry
    ])
    assert hidden_inside(points, AROUND, rule).tolist() == [False, False, True, False, False]


def test_the_unseen_back_of_a_one_sided_object_is_not_a_floater() -> None:
    # Seen from one side only, a point 1 cm behind the front may be the back of a thin object.
    floater = (FACING * (RADIUS - 0.010))[None]
    assert not hidden_inside(floater, REAL, ConsistencyRule())[0]
    assert hidden_inside(floater, AROUND, ConsistencyRule())[0]


def test_too_few_views_judge_nothing() -> None:
    floater = (FACING * (RADIUS - 0.010))[None]
    assert not hidden_inside(floater, AROUND, ConsistencyRule(min_real_views=len(AROUND) + 1))[0]


def test_a_prior_view_is_superseded_where_real_views_measured_its_surface_only() -> None:
    rule = ConsistencyRule()
    behind = keyframe(180.0, 0.0)  # sees the -x half, which no real view measured (but for its rim)
    same_side = keyframe(10.0, 25.0)
    assert superseded_pixels(behind, REAL, rule)[behind.mask].mean() < 0.1
    cut = superseded_pixels(same_side, REAL, rule)
    object_pixels = same_side.mask & (same_side.depth > 0)
    assert cut[object_pixels].mean() > 0.9
    assert not cut[~object_pixels].any()
    # A prior that guesses the surface 5 cm deeper than measured is not "measured" (it may be the far side).
    deeper = dataclasses.replace(same_side, depth=np.where(same_side.depth > 0, same_side.depth + 0.05, 0.0)
                                 .astype(np.float32))
    assert superseded_pixels(deeper, REAL, rule)[object_pixels].mean() < 0.1


def test_supersede_prior_weights_follow_the_real_keyframes() -> None:
    mapper = MappingConfig(init_budget=2000).setup()
    mapper.add_keyframe(REAL[0])
    prior = dataclasses.replace(keyframe(10.0, 25.0), is_virtual=True,
                                certainty=np.full((96, 128), 0.7, np.float32))
    prior_id = mapper.add_keyframe(prior, densify=False)
    assert supersede_prior(mapper, ConsistencyRule()) > 0
    weight = mapper._keyframes[prior_id].certainty.numpy()  # noqa: SLF001
    assert weight.min() == 0.0
    assert weight.max() == pytest.approx(0.7)  # where no real view looked the prior keeps its own certainty
    assert supersede_prior(mapper, ConsistencyRule(supersede=False)) == 0
    assert mapper._keyframes[prior_id].certainty.numpy().min() == pytest.approx(0.7)  # noqa: SLF001
    assert mapper.keyframe(prior_id).certainty is prior.certainty  # the keyframe's own stays


def test_consistency_pass_removes_floaters_and_free_space_but_keeps_the_model() -> None:
    mapper = MappingConfig(init_budget=3000).setup()
    for kf in AROUND:
        mapper.add_keyframe(kf, densify=False)
    n_surface = mapper.field.num
    cam = AROUND[0].T_object_camera[:3, 3]
    in_front = cam / np.linalg.norm(cam) * (RADIUS + 0.03)
    pts = np.stack([FACING * (RADIUS - 0.010), in_front, np.array([0.0, 0.0, -RADIUS])])
    mapper.field.append(GaussianField.from_points(pts, np.full((3, 3), 0.5), np.full(3, 0.002), 0.9))
    mapper._adam.append_rows(3)  # noqa: SLF001
    removed = consistency_pass(mapper, ConsistencyRule(), carve_tolerance_m=0.005)
    means, _ = mapper.centres()
    assert removed >= 2
    assert not np.any(np.linalg.norm(means - pts[0], axis=1) < 1e-6)
    assert not np.any(np.linalg.norm(means - pts[1], axis=1) < 1e-6)
    assert np.any(np.linalg.norm(means - pts[2], axis=1) < 1e-6)
    assert mapper.field.num >= 0.98 * n_surface + 1  # the measured surface stays
