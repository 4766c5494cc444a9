"""`unpose bench-frame`: one held-out real frame estimated from a model of the scene's other frames.

LM-O scene 2's frame 3 is the one frame with real (Kinect) depth of the whole scene; the data stay
in ../shared (tests skip without them).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from unpose_core.eval.held_out_frame import HeldOutConfig, best_overlap, run
from unpose_core.eval.protocol import ObjectSequence, select_references
from unpose_core.io.bop import BopScene


def test_best_overlap_picks_the_label_with_the_highest_iou_and_none_when_nothing_overlaps() -> None:
    labels = np.zeros((20, 20), np.uint16)
    labels[2:10, 2:10] = 1  # the object, as the segmenter saw it
    labels[2:10, 10:18] = 2  # a neighbour the mask touches a little
    mask = np.zeros((20, 20), bool)
    mask[3:10, 3:11] = True
    region, iou = best_overlap(labels, mask)
    assert np.array_equal(region, labels == 1)
    assert iou == pytest.approx(49 / 71)  # 7x7 shared; 64 + 56 - 49 in either
    nothing, zero = best_overlap(np.zeros_like(labels), mask)
    assert not nothing.any()
    assert zero == 0.0


def test_references_never_include_the_held_out_frame(lmo_scene: Path) -> None:
    seq = ObjectSequence(BopScene(lmo_scene), 11)
    assert 3 in select_references(seq, 8)  # the first frame where the glue is well visible ...
    refs = select_references(seq, 8, exclude={3})
    assert 3 not in refs  # ... is kept out when it is the frame to estimate
    assert len(refs) == 8


def test_the_glue_is_found_on_the_real_depth_frame_from_an_eight_view_model(lmo_scene: Path) -> None:
    estimates = run(HeldOutConfig(lmo_scene, 3, (11,), views=8))
    by_mask = {e.mask_source: e for e in estimates}
    dataset = by_mask["dataset"]
    assert 3 not in dataset.references
    assert dataset.mask_iou == 1.0
    assert dataset.within_tenth_diameter, f"ADD(-S) {dataset.errors.add_s * 1e3:.1f} mm"
    # The segmenter's best cluster is reported with its overlap, whatever its pose came out as.
    segmenter = by_mask["segmenter"]
    assert 0.0 < segmenter.mask_iou < 1.0
    assert segmenter.mask_pixels > 0


def test_the_cli_refuses_a_frame_without_depth_in_one_line(lmo_scene: Path, tmp_path: Path) -> None:
    done = subprocess.run([sys.executable, "-m", "unpose_ros.cli", "bench-frame", "--scene", str(lmo_scene),
                           "--frame", "999999", "--objects", "11", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 2
    assert "frame 999999" in done.stdout
    assert not (tmp_path / "results.json").exists()
