"""Setting "estimated": tie the GT frame to where the final model places the first reference.

Views placed by the system pull the model's surfaces, and with them the frame the model is in, away
from the first keyframe's fixed pose: on LM-O (N = 16, estimated) the test poses of a run were off
by about the same offset, up to 17 mm and 7 deg (spread 1-4 mm, 1-3 deg). The first reference's
given pose is still the tie (the protocol's only one), made where the final model places that view:
its cloud fitted to the model with the rotation held (:meth:`Tracker.fit_position`; a partial view
fixes the position far better than the rotation: refitting the rotation too turned the eggbox's
tie 3 deg the wrong way). Rotation votes from the references' odometry (not used) brought the
eggbox's turn from 7 to 3 deg but raised its ADD AUC by 1.3 only, and lowered the glue's by 1.3.
Both wirings of the benchmark (in process, through the graph) call :func:`retie`.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

import numpy as np

from unpose_core.pipeline.masked_depth import robust_mask
from unpose_core.tracking import TrackingError, TrackingState

if TYPE_CHECKING:
    from collections.abc import Sequence

    from unpose_core.eval.protocol import ReferenceView
    from unpose_core.interfaces import FloatArray
    from unpose_core.pipeline import SessionConfig
    from unpose_core.tracking import ObjectModel

log = logging.getLogger(__name__)


def tie_applies(references: Sequence[ReferenceView]) -> bool:
    """Whether the system placed some reference (setting "estimated" with N > 1): then the model can have moved."""
    return any(ref.T_object_camera is None for ref in references[1:])


def retie(model: ObjectModel, first: ReferenceView, T_gt_ours: FloatArray, cfg: SessionConfig) -> FloatArray:
    """``T_gt_ours`` made again where ``model`` places the first reference (kept when that fit is unhealthy)."""
    if first.T_object_camera is None:
        msg = "the first reference must carry its pose: it fixes the object frame"
        raise ValueError(msg)
    T_gt_c0 = np.asarray(first.T_object_camera, np.float64)
    T_c0_ours = np.linalg.inv(T_gt_c0) @ T_gt_ours  # where initialisation put the first view
    obs = first.observation
    cleaned = robust_mask(np.asarray(obs.frame.depth), obs.mask, obs.frame.intrinsics.fx, cfg.observation).mask
    try:
        fit = cfg.tracker.setup(model).fit_position(obs.frame, cleaned, T_c0_ours)
    except (TrackingError, ValueError, np.linalg.LinAlgError) as err:
        log.info("first reference not refitted (%s): frame tie kept from initialisation", err)
        return np.asarray(T_gt_ours, np.float64)
    if fit.state != TrackingState.OK or fit.T_camera_object is None:
        log.info("first reference not refitted (%s): frame tie kept from initialisation", fit.reason)
        return np.asarray(T_gt_ours, np.float64)
    log.info("frame tie moved %.1f mm by the first view's fit",
             1e3 * float(np.linalg.norm(fit.T_camera_object[:3, 3] - T_c0_ours[:3, 3])))
    return np.asarray(T_gt_c0 @ fit.T_camera_object, np.float64)
