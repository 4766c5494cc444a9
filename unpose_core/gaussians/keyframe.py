"""The data a mapper takes and reports: keyframes (real or virtual views) and optimisation summaries."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np
    import numpy.typing as npt

    from unpose_core.interfaces import CameraIntrinsics, Float32Array, FloatArray, UInt8Array


@dataclass(frozen=True)
class Keyframe:
    """One real or virtual view of the object used for mapping."""

    color: UInt8Array
    """(H, W, 3) RGB."""
    depth: Float32Array
    """(H, W) metres, 0 = no measurement."""
    mask: npt.NDArray[np.bool_]
    """(H, W) pixels of the object."""
    intrinsics: CameraIntrinsics
    """Camera of the images (pinhole; for ``orthographic`` views fx, fy are pixels per metre)."""
    T_object_camera: FloatArray
    """(4, 4) camera pose in the object frame."""
    certainty: Float32Array | None = None
    """(H, W) per-pixel weight C >= 0 (the prior's confidence); None = 1 everywhere."""
    is_virtual: bool = False
    """True for the prior's generated views."""
    orthographic: bool = False
    """Orthographic projection (the prior's Wonder3D views)."""



@dataclass(frozen=True)
class MappingStats:
    """Summary of one :meth:`Mapper.optimize` call."""

    iterations: int
    first_loss: float
    """Mean loss of the first pass over the window (one iteration per keyframe)."""
    last_loss: float
    """Mean loss of the last pass over the window."""
    depth_l1: float
    """Mean over the last pass of the window of the gated depth L1 per mask pixel, metres."""
    num_gaussians: int
    pruned: int
    seconds: float
    stopped: bool = False
    """``should_stop`` ended the call before ``iterations`` steps (``iterations`` counts those done)."""

