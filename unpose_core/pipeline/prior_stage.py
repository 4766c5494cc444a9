"""Prior stage: the first view of an object -> its real keyframe and the prior's aligned virtual views.

1. Clean the depth, back-project the masked pixels (the observed cloud P0).
2. The multi-view prior generates k views with per-pixel variance (embedded, Wonder3D or none).
3. Alignment: PCA-eigenvalue scale, then rigid ICP onto P0; certainty C = exp(C^ / Var).
4. The object frame: given (a benchmark's ground-truth model frame), the alignment's, or the first
   camera's axes at the observed cloud's centre.
The prior node hosts this stage; :class:`~unpose_core.pipeline.session.ObjectSession` calls it in process.
"""

from __future__ import annotations

import logging
import time
from typing import TYPE_CHECKING

import numpy as np

from unpose_core.errors import UnposeError
from unpose_core.gaussians.keyframe import Keyframe
from unpose_core.geometry.pointcloud import backproject, invert
from unpose_core.pipeline.masked_depth import robust_mask
from unpose_core.pipeline.records import InitialKeyframes
from unpose_core.prior.alignment import align_prior
from unpose_core.prior.interface import PriorInput
from unpose_core.tracking.observation import clean_depth

if TYPE_CHECKING:
    import numpy.typing as npt

    from unpose_core.interfaces import FloatArray, RgbdFrame
    from unpose_core.pipeline.config import SessionConfig
    from unpose_core.prior.interface import MultiViewPrior

log = logging.getLogger(__name__)


class PipelineError(UnposeError):
    """A stage cannot do what was asked (not initialised, unusable view, bad files, unknown backend)."""


def make_prior(cfg: SessionConfig) -> MultiViewPrior | None:
    """The configured prior backend (None = observation only).

    Raises:
        PipelineError: On an unknown backend name.
        CheckpointError: When the Wonder3D checkpoint, posterior or VGGT path is not set or missing.

    """
    if cfg.prior == "none":
        return None
    if cfg.prior == "wonder3d":
        from unpose_core.prior.wonder3d.adapter import Wonder3DMultiViewPrior  # noqa: PLC0415
        from unpose_core.prior.wonder3d.config import Wonder3DConfig  # noqa: PLC0415

        w = cfg.wonder3d
        return Wonder3DMultiViewPrior.from_paths(w.checkpoint, w.laplace_path,
                                                 Wonder3DConfig(device=w.device, steps=w.steps, seed=cfg.seed),
                                                 vggt_checkpoint=w.vggt_checkpoint)
    if cfg.prior != "embedded":
        msg = f"unknown prior backend {cfg.prior!r} (embedded, wonder3d or none)"
        raise PipelineError(msg)
    from unpose_core.prior.embedded import EmbeddedPriorConfig  # noqa: PLC0415

    return EmbeddedPriorConfig(seed=cfg.seed).setup()


def default_object_frame(points: FloatArray) -> FloatArray:
    """T_object_camera with the camera's axes at the observed cloud's centre."""
    T = np.eye(4)
    T[:3, 3] = -np.median(points, axis=0)
    return T


class PriorStage:
    """Builds the initial keyframes of new objects (one prior shared by all of them)."""

    def __init__(self, cfg: SessionConfig, prior: MultiViewPrior | None = None, *, build_prior: bool = True) -> None:
        """Use ``prior``, else the configured backend (``build_prior=False``: observation only)."""
        self.cfg = cfg
        self.prior = prior if prior is not None else (make_prior(cfg) if build_prior else None)

    def initialize(self, frame: RgbdFrame, mask: npt.NDArray[np.generic], *,
                   T_object_camera: FloatArray | None = None, min_pixels: int = 100) -> InitialKeyframes:
        """The real first keyframe and the aligned prior views of one object (steps 1-4 above)."""
        cfg = self.cfg
        depth = clean_depth(frame.depth)
        m = np.asarray(mask).astype(bool)
        if m.shape != depth.shape:
            return InitialKeyframes(False, f"mask {m.shape} and depth {depth.shape} sizes disagree", None, (), None,
                                    np.eye(4))
        m = robust_mask(depth, m, frame.intrinsics.fx, cfg.observation).mask
        points, _ = backproject(depth, frame.intrinsics, m)
        if len(points) < min_pixels:
            return InitialKeyframes(False, f"only {len(points)} masked pixels with depth (< {min_pixels})", None, (),
                                    None, np.eye(4))
        alignment, reason, t_prior, t_align = None, "", 0.0, 0.0
        if self.prior is not None:
            t0 = time.perf_counter()
            views = self.prior.generate(PriorInput(frame.color, depth, m, frame.intrinsics))
            t_prior = time.perf_counter() - t0
            alignment = align_prior(views, points, cfg.alignment, first_keyframe_id=1)
            t_align = alignment.seconds
            if not alignment.ok:
                reason = f"prior not used: {alignment.reason}"
                log.warning("%s (without a prior view the model starts from the observation alone)", reason)
        if T_object_camera is None:
            T_object_camera = (invert(alignment.T_input_object) if alignment is not None and alignment.ok
                               else default_object_frame(points))
        T_oc = np.asarray(T_object_camera, dtype=np.float64)
        real = Keyframe(frame.color, depth, m, frame.intrinsics, T_oc)
        virtual: tuple[Keyframe, ...] = ()
        if alignment is not None and alignment.ok:
            virtual = tuple(
                Keyframe(vk.color, vk.depth, vk.mask, vk.intrinsics, T_oc @ vk.T_input_view,
                         certainty=vk.certainty if cfg.use_uncertainty else None, is_virtual=True, orthographic=True)
                for vk in alignment.keyframes)
        return InitialKeyframes(True, reason, real, virtual, alignment, invert(T_oc), t_prior, t_align)
