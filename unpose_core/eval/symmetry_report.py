"""The detected symmetry of a reconstruction set beside the ground-truth model's (BOP models_info)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial.transform import Rotation

from unpose_core.eval.results import SymmetryReport
from unpose_core.tracking import ObjectModel
from unpose_core.tracking.symmetry import Symmetry, detect_symmetry

if TYPE_CHECKING:
    from unpose_core.interfaces import FloatArray, UInt8Array
    from unpose_core.io.bop import ModelInfo


def _axes_of(rotations: list[FloatArray]) -> list[FloatArray]:
    axes = []
    for R in rotations:
        v = Rotation.from_matrix(R).as_rotvec()
        if np.linalg.norm(v) > 1e-6:
            axes.append(v / np.linalg.norm(v))
    return axes


def _axis_error_deg(truth: list[FloatArray], found: list[FloatArray]) -> float:
    if not truth or not found:
        return float("nan")
    # An axis has no sign: a turn about -a is the inverse turn about a.
    return max(min(float(np.degrees(np.arccos(np.clip(abs(t @ f), 0.0, 1.0)))) for f in found) for t in truth)


def symmetry_report(points: FloatArray, colors: UInt8Array | None, info: ModelInfo) -> SymmetryReport:
    """Detect on the reconstruction (GT model frame) as the tracking stage does on its model; compare."""
    detected = detect_symmetry(ObjectModel.from_points(points, colors)) if len(points) else Symmetry()
    found = [a for a, _ in detected.continuous_axes] + _axes_of([e.T[:3, :3] for e in detected.discrete])
    truth = [np.asarray(a, np.float64) / np.linalg.norm(a) for a, _ in info.symmetries_continuous]
    truth += _axes_of([np.asarray(T)[:3, :3] for T in info.symmetries_discrete])
    gt_kind = "continuous" if info.symmetries_continuous else "discrete" if info.symmetries_discrete else "none"
    gt_count = len(info.symmetries_continuous) or len(info.symmetries_discrete)
    count = len(detected.continuous_axes) or len(detected.discrete)
    return SymmetryReport(detected.kind, count, gt_kind, gt_count, _axis_error_deg(truth, found))
