"""Views the tracker saw its object from, recalled after a loss before a global registration.

An arm comes back to where it has been (a home pose, the start of a scan, a second pass over the
table); a camera that lost its object for a moment usually sees it again from a view it already
tracked. Trying those few poses with ICP costs a few ms, a global registration 0.2-1 s (and in the
node graph every frame of it is lost). Each remembered view keeps the observed cloud's centroid,
so a view seen again from a shifted position is tried moved by the centroid's shift too.

The poses are in the current model's object frame: whoever changes that frame (a provisional model
replaced by the real one) moves them into the new frame (:meth:`ViewMemory.reframe`) or clears them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from unpose_core.geometry.pointcloud import rotation_angle_deg, rotation_angles_deg

if TYPE_CHECKING:
    import numpy.typing as npt

    from unpose_core.interfaces import FloatArray


@dataclass(frozen=True)
class RememberedView:
    """One healthy pose and where the object's observed cloud was then."""

    T_camera_object: FloatArray
    centroid: FloatArray
    """(3,) centroid of the observed cloud, camera frame."""


def _same_view(a: FloatArray, b: FloatArray, max_deg: float, max_m: float) -> bool:
    return (rotation_angle_deg(a[:3, :3], b[:3, :3]) < max_deg
            and float(np.linalg.norm(a[:3, 3] - b[:3, 3])) < max_m)


class ViewMemory:
    """Up to ``capacity`` views at least ``distinct_deg`` or ``distinct_m`` apart; the oldest goes when full.

    A view like a remembered one adds nothing (the memory must not slide along with the track: it would
    hold only the last pose).
    """

    def __init__(self, capacity: int, distinct_deg: float, distinct_m: float) -> None:
        """``distinct_deg`` / ``distinct_m``: closer than both is the same view."""
        self.capacity = capacity
        self.distinct_deg = distinct_deg
        self.distinct_m = distinct_m
        self.views: list[RememberedView] = []

    def __len__(self) -> int:
        """Number of remembered views."""
        return len(self.views)

    def remember(self, T_camera_object: FloatArray, centroid: FloatArray) -> None:
        """Keep this view unless a remembered one is the same view."""
        if self.capacity <= 0 or any(_same_view(v.T_camera_object, T_camera_object, self.distinct_deg,
                                                self.distinct_m) for v in self.views):
            return
        self.views.append(RememberedView(np.array(T_camera_object, np.float64), np.array(centroid, np.float64)))
        del self.views[:-self.capacity]

    def candidates(self, centroid: FloatArray) -> FloatArray:
        """(2K, 4, 4) starting poses: each view as it was, and moved by the centroid's shift since."""
        if not self.views:
            return np.zeros((0, 4, 4))
        T = np.stack([v.T_camera_object for v in self.views])
        shifted = T.copy()
        shifted[:, :3, 3] += np.asarray(centroid, np.float64)[None] - np.stack([v.centroid for v in self.views])
        return np.concatenate([T, shifted])

    def nearest(self, T_camera_object: FloatArray) -> tuple[FloatArray, npt.NDArray[np.intp]]:
        """For (N, 4, 4) poses: the rotation to the nearest remembered view (degrees) and that view's index."""
        deg = rotation_angles_deg(np.asarray(T_camera_object)[:, :3, :3],
                                  np.stack([v.T_camera_object[:3, :3] for v in self.views]))
        index = np.argmin(deg, axis=1)
        return deg[np.arange(len(deg)), index], index

    def reframe(self, T_old_new: FloatArray) -> None:
        """Express every view in a new object frame (``T_camera_new = T_camera_old @ T_old_new``)."""
        D = np.asarray(T_old_new, np.float64)
        self.views = [RememberedView(v.T_camera_object @ D, v.centroid) for v in self.views]

    def clear(self) -> None:
        """Forget every view (the object frame changed, or tracking restarts from nothing)."""
        self.views = []
