"""Setting "estimated": tie the GT frame to where the final model places the first reference.

Views placed by the system pull the model's surfaces, and with them the frame the model is in, away
from the first keyframe's fixed pose: on LM-O (N = 16, estimated) the test poses of a run were off
by about the same offset, up to 17 mm and 7 deg (spread 1-4 mm, 1-3 deg). The first reference's
given pose is still the tie (the protocol's only one), made where the final model places that view:
its cloud fitted to the model with the rotation held (:meth:`Tracker.fit_position`; a partial view
fixes the position far better than the rotation: refitting the rotation too turned the eggbox's
tie 3 deg the wrong way). Rotation votes from the references' odometry (not used) brought the
eggbox's turn from 7 to 3 deg but raised its ADD AUC by 1.3 only, and lowered the glue's by 1.3.
Both wirings of the benchmark (in process, through the graph) call :func:`first_view_in_model`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from unpose_core.pipeline.masked_depth import robust_mask
from unpose_core.tracking import TrackingError, TrackingState

if TYPE_CHECKING:
    import numpy.typing as npt

    from unpose_core.interfaces import FloatArray, RgbdFrame
    from unpose_core.pipeline import SessionConfig
    from unpose_core.tracking import ObjectModel


def first_view_in_model(model: ObjectModel, frame: RgbdFrame, mask: npt.NDArray[np.generic],
                        T_camera_object: FloatArray, cfg: SessionConfig) -> FloatArray | None:
    """``T_camera_object`` of the first view in ``model``: its position refitted; None when the fit is unhealthy."""
    cleaned = robust_mask(np.asarray(frame.depth), mask, frame.intrinsics.fx, cfg.observation).mask
    try:
        fit = cfg.tracker.setup(model).fit_position(frame, cleaned, T_camera_object)
    except (TrackingError, ValueError, np.linalg.LinAlgError):
        return None
    return fit.T_camera_object if fit.state == TrackingState.OK else None
