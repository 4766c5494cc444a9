"""A provisional model from an object's first view: tracking starts at once, before the prior and mapping.

The first real model takes seconds (the prior, its alignment, a first mapping pass; 5-10 s while the
nodes share two cores), and a camera stream does not wait. The surface the first view measured is
enough for frame-to-frame ICP over those seconds, so the tracking stage tracks that partial cloud
(model version 0) until the first real model arrives. Nothing is learnt from it: no keyframes, no
registration (a partial cloud registers anywhere), no backend requests.

Its object frame is the first camera's axes at the observed cloud's centre (the prior stage's default
frame). The real model's frame is fixed at the prior's first view. At the swap the tracked pose is
carried over through that view: exactly where this stage tracked the prior's first frame (the pose
there is in the history), else through the view the provisional model was built from (off by the camera
motion between the two frames, which the next ICP step takes up).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from unpose_core.geometry.pointcloud import backproject, invert, transform
from unpose_core.pipeline.prior_stage import default_object_frame
from unpose_core.tracking import ObjectModel
from unpose_core.tracking.observation import clean_depth

if TYPE_CHECKING:
    from collections.abc import Mapping

    import numpy.typing as npt

    from unpose_core.interfaces import FloatArray, RgbdFrame

PROVISIONAL_VERSION = 0
"""The model version a provisional model carries (real models count from 1)."""


@dataclass(frozen=True)
class ProvisionalModel:
    """The first view's surface as a model, and where that view saw it from."""

    model: ObjectModel
    T_object_camera: FloatArray
    """The view it was built from, in the provisional object frame."""
    stamp_ns: int


def view_model(frame: RgbdFrame, mask: npt.NDArray[np.generic], min_points: int = 100) -> ProvisionalModel | None:
    """The masked surface of ``frame`` as a model (normals towards the camera); None when too little is seen."""
    points, colors = backproject(clean_depth(frame.depth), frame.intrinsics, np.asarray(mask, bool), frame.color)
    if len(points) < min_points:
        return None
    T_oc = default_object_frame(points)
    model = ObjectModel.from_points(transform(T_oc, points), colors, version=PROVISIONAL_VERSION)
    # One view is an open shell: "away from the centroid" is no rule there, "towards the camera" is.
    camera = T_oc[:3, 3]
    normals = model.normals.copy()
    away = ((camera - model.points) * normals).sum(axis=1) < 0
    normals[away] *= -1.0
    return ProvisionalModel(replace(model, normals=normals), T_oc, frame.stamp_ns)


def carried_pose(T_camera_provisional: FloatArray, provisional: ProvisionalModel,
                 history: Mapping[int, FloatArray], first_view: tuple[int, FloatArray]) -> FloatArray:
    """``T_camera_object`` in the real model's frame of a pose tracked against ``provisional``.

    ``history``: stamp -> tracked ``T_camera_object`` (provisional frame); ``first_view``: the real model's
    first view, (stamp, ``T_object_camera``).
    """
    stamp_ns, T_object_camera_first = first_view
    T_first_provisional = history.get(stamp_ns, invert(provisional.T_object_camera))
    return np.asarray(T_camera_provisional) @ invert(T_first_provisional) @ invert(T_object_camera_first)
