"""Wonder3D backend of the multi-view prior: 6 colour + 6 normal views with per-pixel variance.

A diffusers/transformers port of Wonder3D's cross-domain multi-view diffusion model (Long et al.,
CVPR 2024; xxlong0/Wonder3D) that loads the released checkpoint folder strictly from a local path,
wrapped as the denoiser of the last-layer Laplace uncertainty engine (:mod:`unpose_core.prior`).

Typical use::

    prior = Wonder3DPrior.from_pretrained("/models/wonder3d-v1.0", Wonder3DConfig(laplace_path="llla.safetensors"))
    views = prior.generate(rgb_crop, mask)      # PriorViewsResult

Read from Wonder3D's code (mvdiffusion/models, pipelines, data, configs, NeuS): module and parameter
names, the multi-view and cross-domain attention, the 10-d ``e_de_da_sincos`` camera/task embedding,
epsilon prediction, the batch order (normals first), the zero-embedding + zero-latent unconditional
branch. Assumed, not checked against the real weights (no download possible here):

* ``unet/config.json`` of wonder3d-v1.0 carries (or, via :data:`.checkpoint.DEFAULT_UNET_OVERRIDES`,
  gets) ``in_channels=8, num_views=6, cd_attention_mid=True, projection_class_embeddings_input_dim=10``
  and no option outside Wonder3D's schema; keys are the current names or the legacy ones
  ``attn_joint(_twice)`` / ``norm_joint(_twice)`` that Wonder3D's ``from_pretrained_2d`` renames.
* The VAE and CLIP folders are standard diffusers / transformers layouts (legacy VAE attention names
  and CLIP ``position_ids`` are tolerated); the scheduler is SD's DDIM config (scaled_linear
  0.00085-0.012, leading spacing, steps_offset 1, set_alpha_to_one False).
* Positive azimuth moves the camera to the input camera's right; normal maps are in the input view's
  OpenGL frame (``normal_system: front``); the image square spans [-1, 1] (see :mod:`.cameras`).
* Default guidance 1 (the release config and README; the gradio demo uses 3). Sampling is DDIM with
  eta = 0 (Wonder3D's config uses eta = 1). With guidance, the conditional and unconditional branches
  are separate UNet calls; Wonder3D batches them together, which makes its cross-domain attention pair
  unconditional with conditional images -- we do not reproduce that.
"""

from __future__ import annotations

from unpose_core.prior.wonder3d.cameras import (
    DOMAINS,
    VIEW_AZIMUTHS_DEG,
    VIEW_NAMES,
    camera_embeddings,
    normals_to_view_frames,
    view_poses,
)
from unpose_core.prior.wonder3d.checkpoint import SchedulerSpec, Wonder3DComponents, load_components
from unpose_core.prior.wonder3d.config import Wonder3DConfig
from unpose_core.prior.wonder3d.denoiser import LAST_LAYER, Wonder3DCond, Wonder3DDenoiser
from unpose_core.prior.wonder3d.errors import CheckpointError, Wonder3DError
from unpose_core.prior.wonder3d.fitting import Wonder3DFittingSample, merge_posteriors
from unpose_core.prior.wonder3d.preprocess import CropTransform, prepare_input
from unpose_core.prior.wonder3d.prior import Wonder3DPrior
from unpose_core.prior.wonder3d.result import PriorViewsResult
from unpose_core.prior.wonder3d.unet import UNetMV2DConditionModel

__all__ = [
    "DOMAINS",
    "LAST_LAYER",
    "VIEW_AZIMUTHS_DEG",
    "VIEW_NAMES",
    "CheckpointError",
    "CropTransform",
    "PriorViewsResult",
    "SchedulerSpec",
    "UNetMV2DConditionModel",
    "Wonder3DComponents",
    "Wonder3DCond",
    "Wonder3DConfig",
    "Wonder3DDenoiser",
    "Wonder3DError",
    "Wonder3DFittingSample",
    "Wonder3DPrior",
    "camera_embeddings",
    "load_components",
    "merge_posteriors",
    "normals_to_view_frames",
    "prepare_input",
    "view_poses",
]
