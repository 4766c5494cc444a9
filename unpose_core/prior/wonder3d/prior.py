"""The Wonder3D multi-view prior with pixel-wise epistemic uncertainty (UnPose, Sec. 3.1).

1. Condition: the masked object crop is recentred on a white 256 x 256 square; its VAE latent (extra
   UNet input channels) and CLIP image embedding (cross-attention) condition all 12 images of the
   view set, with the camera/task embedding of each image (:mod:`.cameras`).
2. Sample: deterministic DDIM (eta = 0; Wonder3D's own config samples with eta = 1) from seeded noise,
   with the last-layer Laplace posterior of ``conv_out`` propagating the per-element latent variance
   (:func:`unpose_core.prior.ddim_sample_with_variance`), optional classifier-free guidance.
3. Decode: the mean latent through the VAE, the variance by Monte Carlo over latent samples
   (:mod:`.codec`); split into 6 normal maps and 6 colour images, masks from the normal maps, normals
   rotated into each view's frame, poses of the orthographic camera set (:mod:`.result`).
"""

from __future__ import annotations

import logging
import time
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from unpose_core.prior.ddim import DdimUncertaintyConfig, ddim_sample_with_variance
from unpose_core.prior.laplace import LastLayerLaplace
from unpose_core.prior.schedule import ddim_steps
from unpose_core.prior.wonder3d.cameras import NUM_VIEWS, camera_embeddings
from unpose_core.prior.wonder3d.checkpoint import Wonder3DComponents, load_components
from unpose_core.prior.wonder3d.codec import (
    clip_embedding,
    decode_with_variance,
    encode_latents,
    images_to_tensor,
)
from unpose_core.prior.wonder3d.config import Wonder3DConfig
from unpose_core.prior.wonder3d.denoiser import LAST_LAYER, Wonder3DCond, Wonder3DDenoiser, view_set_condition
from unpose_core.prior.wonder3d.errors import Wonder3DError
from unpose_core.prior.wonder3d.fitting import Wonder3DFittingSample, fit_view_sets
from unpose_core.prior.wonder3d.preprocess import prepare_input
from unpose_core.prior.wonder3d.result import PriorViewsResult, assemble_views

if TYPE_CHECKING:
    from collections.abc import Iterable, Iterator

    from torch import Tensor

    from unpose_core.interfaces import UInt8Array
    from unpose_core.prior.laplace import LaplaceConfig

log = logging.getLogger(__name__)


class Wonder3DPrior:
    """Wonder3D (colour + normal views from one image) with last-layer Laplace uncertainty."""

    def __init__(self, components: Wonder3DComponents, cfg: Wonder3DConfig | None = None) -> None:
        """Wrap loaded components (no posterior yet); see :meth:`from_pretrained`."""
        self.cfg = cfg or Wonder3DConfig()
        self.cfg.validate()
        self.components = components
        self.denoiser = Wonder3DDenoiser(components.unet).eval()
        self._laplace: LastLayerLaplace | None = None
        self.device = next(components.unet.parameters()).device
        self._cameras = camera_embeddings(self.cfg.camera_embedding).to(self.device)

    @classmethod
    def from_pretrained(cls, path: Path | str | None = None, cfg: Wonder3DConfig | None = None) -> Wonder3DPrior:
        """Load a local checkpoint folder (and ``cfg.laplace_path`` when set).

        Args:
            path: The checkpoint folder; default ``cfg.checkpoint``.
            cfg: Options (device, dtype, sampling).

        Raises:
            CheckpointError: If the folder or its weights do not match the architecture.

        """
        cfg = cfg or Wonder3DConfig()
        root = Path(path) if path else Path(cfg.checkpoint)
        components = load_components(root, cfg.torch_device(), cfg.torch_dtype(), cfg.unet_overrides)
        prior = cls(components, replace(cfg, checkpoint=str(root)))
        if cfg.laplace_path:
            prior.load_laplace(cfg.laplace_path)
        return prior

    # -- posterior ------------------------------------------------------------------------------------

    @property
    def laplace(self) -> LastLayerLaplace:
        """The denoiser with its posterior.

        Raises:
            Wonder3DError: If no posterior was fitted or loaded.

        """
        if self._laplace is None:
            msg = "no Laplace posterior: call fit_laplace(...) or load_laplace(path) first"
            raise Wonder3DError(msg)
        return self._laplace

    def set_laplace(self, laplace: LastLayerLaplace) -> None:
        """Use ``laplace`` (built on :attr:`denoiser`) for the variance."""
        if laplace.model is not self.denoiser:
            msg = "the posterior must be attached to this prior's denoiser"
            raise Wonder3DError(msg)
        self._laplace = laplace

    def load_laplace(self, path: Path | str) -> LastLayerLaplace:
        """Load a posterior saved by :meth:`save_laplace`; its MAP must be this checkpoint's conv_out."""
        self._laplace = LastLayerLaplace.load(path, self.denoiser, LAST_LAYER)
        return self._laplace

    def save_laplace(self, path: Path | str) -> None:
        """Write the current posterior (safetensors)."""
        self.laplace.save(path)

    def fit_laplace(self, samples: Iterable[Wonder3DFittingSample], cfg: LaplaceConfig) -> LastLayerLaplace:
        """Fit the last-layer Laplace posterior of ``conv_out`` and use it from now on.

        Args:
            samples: Input views, with ground-truth views or (None) the model's own samples as x_0.
            cfg: Fitting options; its noise schedule is replaced by the checkpoint's.

        """
        cfg = replace(cfg, schedule=self.components.scheduler.schedule)
        posterior = fit_view_sets(self.denoiser, LAST_LAYER, self._fitting_sets(samples), cfg)
        self._laplace = LastLayerLaplace(self.denoiser, posterior, LAST_LAYER)
        return self._laplace

    def _fitting_sets(self, samples: Iterable[Wonder3DFittingSample]) -> Iterator[tuple[Tensor, Wonder3DCond]]:
        for k, sample in enumerate(samples):
            image, _ = prepare_input(sample.rgb, np.asarray(sample.mask, dtype=bool), self.cfg.resolution,
                                     self.cfg.crop_size)
            cond, uncond = self.condition(image)
            if sample.target_normals is not None and sample.target_colors is not None:
                views = np.concatenate([sample.target_normals, sample.target_colors])
                x0 = encode_latents(self.components.vae, images_to_tensor(views), self.cfg.decode_chunk)
            else:
                x0 = self.sample_latents(cond, uncond, seed=self.cfg.seed + k)
            yield x0.to(self.device), cond

    # -- sampling -------------------------------------------------------------------------------------

    def condition(self, image: UInt8Array) -> tuple[Wonder3DCond, Wonder3DCond]:
        """(conditional, unconditional) view-set conditions of a prepared input image."""
        c = self.components
        latent = encode_latents(c.vae, images_to_tensor(image[None]))
        embed = clip_embedding(c.image_encoder, c.feature_extractor, image)
        dtype = c.unet.conv_in.weight.dtype
        latent = latent.to(self.device, dtype)
        embed = embed.to(self.device, dtype)
        cams = self._cameras.to(dtype)
        return view_set_condition(latent, embed, cams), view_set_condition(latent, embed, cams, unconditional=True)

    def _ddim_config(self) -> DdimUncertaintyConfig:
        cfg, spec = self.cfg, self.components.scheduler
        return DdimUncertaintyConfig(
            num_steps=cfg.steps, mc_samples=cfg.mc_samples, mc_every=cfg.mc_every, mc_chunk=cfg.mc_chunk,
            guidance_scale=cfg.guidance_scale, schedule=spec.schedule, timestep_spacing=spec.timestep_spacing,
            steps_offset=spec.steps_offset, set_alpha_to_one=spec.set_alpha_to_one, seed=cfg.seed,
            progress=cfg.progress)

    def initial_noise(self, seed: int) -> Tensor:
        """x_T (12, 4, h, w) float32 on the device, drawn on the CPU (same on every device)."""
        f = 2 ** (len(self.components.vae.config["block_out_channels"]) - 1)
        side = self.cfg.resolution // f
        shape = (2 * NUM_VIEWS, self.components.unet.config["out_channels"], side, side)
        return torch.randn(shape, generator=torch.Generator().manual_seed(seed)).to(self.device)

    def sample_latents(self, cond: Wonder3DCond, uncond: Wonder3DCond, seed: int) -> Tensor:
        """Plain guided DDIM (eta = 0, no variance) from seeded noise; (12, 4, h, w) float32."""
        ddim = self._ddim_config()
        x = self.initial_noise(seed)
        g = ddim.guidance_scale
        with torch.no_grad():
            for step in ddim_steps(ddim.schedule, ddim.num_steps, ddim.timestep_spacing, ddim.steps_offset,
                                   ddim.set_alpha_to_one):
                t = torch.full((x.shape[0],), step.t, dtype=torch.int64, device=self.device)
                eps = self.denoiser(x, t, cond).float()
                if g != 1.0:
                    eps_u = self.denoiser(x, t, uncond).float()
                    eps = eps_u + g * (eps - eps_u)
                x = step.coef_x * x + step.coef_eps * eps
        return x

    def generate(self, rgb_crop: UInt8Array, mask: np.ndarray, seed: int | None = None) -> PriorViewsResult:
        """Generate the 6 colour + 6 normal views of the object with their per-pixel variance.

        Args:
            rgb_crop: (H, W, 3) uint8 RGB crop of the first observation around the object.
            mask: (H, W) bool object mask in the crop.
            seed: Seed of the initial noise and Monte-Carlo draws (default ``cfg.seed``).

        Returns:
            The prior views (see :class:`PriorViewsResult`).

        Raises:
            Wonder3DError: On bad inputs or when no Laplace posterior is set.

        """
        laplace = self.laplace
        seed = self.cfg.seed if seed is None else seed
        tic = time.perf_counter()
        image, transform = prepare_input(rgb_crop, mask, self.cfg.resolution, self.cfg.crop_size)
        cond, uncond = self.condition(image)
        ddim = replace(self._ddim_config(), seed=seed)
        mc_gen = torch.Generator().manual_seed(seed + 1)
        mean, var, diags = ddim_sample_with_variance(laplace, self.initial_noise(seed), cond, ddim, mc_gen, uncond)
        images, pixel_var = decode_with_variance(self.components.vae, mean, var, samples=self.cfg.decode_samples,
                                                 generator=torch.Generator().manual_seed(seed + 2),
                                                 chunk=self.cfg.decode_chunk)
        log.info("wonder3d: %d steps, S=%d, %d decoder samples in %.1f s", ddim.num_steps, ddim.mc_samples,
                 self.cfg.decode_samples, time.perf_counter() - tic)
        return assemble_views(images, pixel_var, mean, var, image, transform=transform,
                              background_level=self.cfg.background_level, camera_distance=self.cfg.camera_distance,
                              ortho_extent=self.cfg.ortho_extent, diagnostics=diags)
