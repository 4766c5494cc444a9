"""Robust masked depth: occluders inside a mask, flying pixels and the table behind the edge are not object surface."""

from __future__ import annotations

import numpy as np

from unpose_core.backend.synthetic import camera_pose, render_real, textured_box
from unpose_core.pipeline.masked_depth import MaskCleaningConfig, robust_mask


def _view() -> tuple[np.ndarray, np.ndarray, float]:
    kf = render_real(textured_box(seed=3), camera_pose(30.0, 35.0, 0.45))
    return kf.depth.copy(), kf.mask.copy(), kf.intrinsics.fx


def test_an_occluder_inside_the_mask_and_the_background_behind_it_are_removed() -> None:
    depth, mask, fx = _view()
    truth = mask.copy()
    rows, cols = np.nonzero(mask)
    # A toy car in front of the object: a block 12 cm closer over a corner of the mask, labelled as the object.
    car = np.zeros_like(mask)
    car[rows.min():rows.min() + 25, cols.min():cols.min() + 40] = True
    depth[car] = depth[mask].min() - 0.12
    # The segmenter's mask also spills 4 px onto the floor 30 cm behind.
    spill = np.zeros_like(mask)
    spill[rows.max() + 1:rows.max() + 5, cols.min():cols.max()] = True
    depth[spill] = depth[mask].max() + 0.3
    given = mask | car | spill
    cleaned = robust_mask(depth, given, fx)
    assert not (cleaned.mask & car & ~truth).any()
    assert not (cleaned.mask & car).any()  # the occluder is in front of object pixels too: none kept
    assert not (cleaned.mask & spill).any()
    kept_truth = (cleaned.mask & truth & ~car).sum() / (truth & ~car).sum()
    assert kept_truth > 0.8  # the object itself stays (minus an eroded edge)
    assert 0.05 < cleaned.rejected_share < 0.5


def test_flying_pixels_at_the_silhouette_are_removed() -> None:
    depth, mask, fx = _view()
    edge = mask & ~np.pad(mask[1:-1, 1:-1] & mask[:-2, 1:-1] & mask[2:, 1:-1] & mask[1:-1, :-2] & mask[1:-1, 2:],
                          1)
    depth[edge] += 0.15  # mixed pixels half way to the background
    cleaned = robust_mask(depth, mask, fx, MaskCleaningConfig(erode_px=0))
    assert (cleaned.mask & edge).sum() < 0.05 * edge.sum()


def test_a_clean_mask_keeps_nearly_everything_and_disabled_keeps_all() -> None:
    depth, mask, fx = _view()
    cleaned = robust_mask(depth, mask, fx)
    assert cleaned.rejected_share < 0.15  # one eroded edge ring and the box's own depth edges
    off = robust_mask(depth, mask, fx, MaskCleaningConfig(enabled=False))
    assert off.rejected_share == 0.0
    assert (off.mask == (mask & (depth > 0))).all()


def _slanted_body() -> tuple[np.ndarray, np.ndarray]:
    """Depth (200 x 220, nothing else measured) of a body 0.60-0.66 m deep from left to right, and its mask."""
    depth = np.zeros((200, 220), np.float32)
    body = np.zeros(depth.shape, bool)
    body[40:100, 50:170] = True
    cols = np.arange(depth.shape[1], dtype=np.float32)
    depth[40:100, 50:170] = (0.60 + 0.06 * (cols[50:170] - 50) / 120)[None, :]
    return depth, body


def test_a_self_occluded_part_behind_a_depth_jump_stays_with_the_object() -> None:
    # A drill-like object: a slanted body and, below it, the handle 3-4 cm behind the body's edge: a depth
    # jump cuts the mask in two, but the handle's depths continue the body's (the piece rule of median
    # depths 5 cm apart threw the handle away, a third of a clean drill mask).
    depth, body = _slanted_body()
    handle = np.zeros(depth.shape, bool)
    handle[100:160, 120:150] = True
    depth[100:160, 120:150] = (0.69 + 0.03 * np.arange(60, dtype=np.float32) / 60)[:, None]
    cleaned = robust_mask(depth, body | handle, 500.0)
    assert (cleaned.mask & handle).sum() > 0.9 * handle.sum()
    assert (cleaned.mask & body).sum() > 0.9 * body.sum()


def test_an_object_long_in_depth_keeps_both_ends() -> None:
    # A bottle lying along the viewing direction: 25 cm deep, 20 px tall, no depth jump anywhere.
    depth = np.zeros((120, 300), np.float32)
    mask = np.zeros(depth.shape, bool)
    mask[50:70, 50:250] = True
    depth[50:70, 50:250] = np.linspace(0.50, 0.75, 200, dtype=np.float32)[None, :]
    cleaned = robust_mask(depth, mask, 500.0)
    assert cleaned.rejected_share < 0.05


def test_an_occluder_a_hand_width_in_front_is_still_another_object() -> None:
    # The same drill-like body with a block 8 cm in front of its near edge inside the mask.
    depth, body = _slanted_body()
    block = np.zeros(depth.shape, bool)
    block[100:150, 40:100] = True
    depth[block] = 0.52
    cleaned = robust_mask(depth, body | block, 500.0)
    assert not (cleaned.mask & block).any()
    assert (cleaned.mask & body).sum() > 0.9 * body.sum()
