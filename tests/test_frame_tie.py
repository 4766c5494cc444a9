"""Setting "estimated": the GT frame is tied to where the final model places the first reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_eval_protocol import SMALL, coloured_box

from unpose_core.eval.frame_tie import retie, tie_applies
from unpose_core.eval.protocol import ObjectSequence, reference_views, select_references, select_test_frames
from unpose_core.eval.unpose_method import UnposeMethod, UnposeMethodConfig
from unpose_core.io.bop import BopScene
from unpose_core.sim.sequence import SequenceConfig, write_sequence

pytestmark = pytest.mark.usefixtures("single_torch_thread")


@pytest.fixture(scope="module")
def sequence(tmp_path_factory: pytest.TempPathFactory) -> ObjectSequence:
    root = tmp_path_factory.mktemp("syn_tie")
    write_sequence(SequenceConfig(coloured_box(root / "box.ply"), n_frames=10, intrinsics=SMALL, seed=5),
                   root / "data", progress=False)
    scene = BopScene(root / "data" / "test" / "000001")
    return ObjectSequence(scene, scene.object_ids[0])


def _estimate(method: UnposeMethod, seq: ObjectSequence, im_id: int) -> np.ndarray:
    T = method.estimate(seq.observe(im_id), mode="per-frame").T_camera_object
    assert T is not None
    return T


def _mm(Ta: np.ndarray, Tb: np.ndarray) -> float:
    return float(np.linalg.norm(Ta[:3, 3] - Tb[:3, 3]) * 1e3)


def test_the_tie_follows_a_model_that_moved_away_from_the_first_keyframe(sequence: ObjectSequence) -> None:
    refs = select_references(sequence, 1)
    first = reference_views(sequence, refs, "estimated")[0]
    method = UnposeMethod("unpose", 0, UnposeMethodConfig())
    method.reconstruct([first])
    tests = select_test_frames(sequence, refs)
    before = [_estimate(method, sequence, im) for im in tests]

    # The model's surfaces move 5.9 mm in its own frame, as fused views placed by the system pull them;
    # the first keyframe keeps its pose, so every estimate goes out that far off.
    shift = torch.tensor([0.004, -0.003, 0.0035], dtype=method.session.field.dtype)
    with torch.no_grad():
        method.session.field.means += shift
        method.session.field.surface += shift
    method.session.optimize(0)  # publishes the moved model to tracking
    drifted = [_estimate(method, sequence, im) for im in tests]
    assert np.median([_mm(a, b) for a, b in zip(drifted, before, strict=True)]) > 5.0

    method.T_gt_ours = retie(method.session.model, first, method.T_gt_ours, method.cfg.session)  # reconstruct()'s last step
    tied = [_estimate(method, sequence, im) for im in tests]
    # Back where they were, but for registration's own scatter on a one-view model (one frame of 9: 5 mm).
    assert np.median([_mm(a, b) for a, b in zip(tied, before, strict=True)]) < 1.5


def test_the_tie_applies_only_where_the_system_placed_a_reference(sequence: ObjectSequence) -> None:
    refs = select_references(sequence, 3)
    assert tie_applies(reference_views(sequence, refs, "estimated"))
    assert not tie_applies(reference_views(sequence, refs, "known"))
    assert not tie_applies(reference_views(sequence, refs[:1], "estimated"))  # the first alone is given
