"""Records that flow between unpose_core modules and, converted at the edge, over ROS topics.

Conventions, stated once for the whole project:
- Units: metres, radians, nanoseconds for stamps. Depth images are float32 metres, 0 = no measurement.
- Colour images are HxWx3 uint8 RGB. Instance-label images are HxW uint16, 0 = background.
- Poses: ``T_A_B`` (4x4, float64) maps points from frame B to frame A: ``p_A = T_A_B @ p_B``.
- Camera frames are optical frames (REP-103): x right, y down, z forward.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
Float32Array = npt.NDArray[np.float32]
UInt8Array = npt.NDArray[np.uint8]
UInt16Array = npt.NDArray[np.uint16]


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of one image stream (pixel centres at integer coordinates, OpenCV)."""

    width: int
    """Image width in pixels."""
    height: int
    """Image height in pixels."""
    fx: float
    """Focal length along x, pixels."""
    fy: float
    """Focal length along y, pixels."""
    cx: float
    """Principal point x, pixels."""
    cy: float
    """Principal point y, pixels."""
    distortion_model: str = ""
    """ROS distortion model name (``plumb_bob``, ``rational_polynomial``, ...); empty = none."""
    distortion: tuple[float, ...] = ()
    """Distortion coefficients in the order of ``distortion_model``."""

    @property
    def K(self) -> FloatArray:  # noqa: N802
        """3x3 camera matrix."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64,
        )

    @classmethod
    def from_K(  # noqa: N802
        cls, K: npt.ArrayLike, width: int, height: int, **kwargs: object,
    ) -> CameraIntrinsics:
        """Build from a 3x3 (or row-major 9-vector) camera matrix."""
        k = np.asarray(K, dtype=np.float64).reshape(3, 3)
        return cls(width, height, float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]),
                   **kwargs)  # type: ignore[arg-type]


@dataclass(frozen=True)
class RgbdFrame:
    """One synchronized camera frame: colour, metric depth, intrinsics and optional labels."""

    stamp_ns: int
    """Acquisition time, nanoseconds since the epoch (ROS time)."""
    frame_id: str
    """Camera optical frame the images are expressed in."""
    color: UInt8Array
    """HxWx3 uint8 RGB."""
    depth: Float32Array
    """HxW float32 metres, 0 = no measurement."""
    intrinsics: CameraIntrinsics
    """Intrinsics of colour and (aligned) depth."""
    labels: UInt16Array | None = None
    """HxW uint16 instance labels, 0 = background, value = object id; None when no segmenter."""
    extras: dict[str, str] = field(default_factory=dict)
    """Provenance (bag path, dataset image id) for logs; never used by algorithms."""

    def object_ids(self) -> list[int]:
        """Sorted ids present in the label image (background excluded)."""
        if self.labels is None:
            return []
        labels = np.asarray(self.labels)
        if labels.dtype.kind == "u":  # a histogram, not a sort: 0.2 ms instead of 2.4 ms at 424x240
            return [int(i) for i in np.flatnonzero(np.bincount(labels.ravel())) if i != 0]
        return [int(i) for i in np.unique(labels) if i != 0]
