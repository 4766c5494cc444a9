"""A tiny, randomly initialised Wonder3D checkpoint in the released folder layout (tests, smoke runs).

Same classes as the real checkpoint -- :class:`UNetMV2DConditionModel` with multi-view and
cross-domain attention, diffusers' ``AutoencoderKL``, transformers' ``CLIPVisionModelWithProjection``
and ``CLIPImageProcessor``, a DDIM scheduler config -- with a few thousand parameters each, written
with ``save_pretrained`` so that :func:`unpose_core.prior.wonder3d.checkpoint.load_components`
reads it exactly as it reads ``wonder3d-v1.0``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch
from diffusers.models.autoencoders.autoencoder_kl import AutoencoderKL
from transformers import CLIPImageProcessor, CLIPVisionConfig, CLIPVisionModelWithProjection

from unpose_core.prior.wonder3d.unet import UNetMV2DConditionModel


@dataclass(frozen=True)
class TinyWonder3DConfig:
    """Sizes of the tiny checkpoint."""

    image_size: int = 32
    """Image resolution the pipeline runs at (the VAE halves it: latents are image_size / 2)."""
    unet_channels: tuple[int, ...] = (8, 16)
    """UNet ``block_out_channels``; the first block is multi-view cross-attention, the last plain."""
    vae_channels: tuple[int, ...] = (8, 16)
    """VAE ``block_out_channels`` (len - 1 downsamplings)."""
    embed_dim: int = 16
    """CLIP projection size = UNet cross-attention size."""
    cd_attention_mid: bool = True
    """Cross-domain attention as in Wonder3D v1.0."""
    multiview_attention: bool = True
    """Multi-view self-attention."""
    seed: int = 0
    """Seed of the random weights."""


def _unet(cfg: TinyWonder3DConfig) -> UNetMV2DConditionModel:
    n = len(cfg.unet_channels)
    unet: UNetMV2DConditionModel = UNetMV2DConditionModel(
        sample_size=cfg.image_size // 2 ** (len(cfg.vae_channels) - 1), in_channels=8, out_channels=4,
        down_block_types=("CrossAttnDownBlockMV2D",) * (n - 1) + ("DownBlock2D",),
        mid_block_type="UNetMidBlockMV2DCrossAttn",
        up_block_types=("UpBlock2D",) + ("CrossAttnUpBlockMV2D",) * (n - 1),
        block_out_channels=cfg.unet_channels, layers_per_block=1, norm_num_groups=4,
        cross_attention_dim=cfg.embed_dim, attention_head_dim=2, class_embed_type="projection",
        projection_class_embeddings_input_dim=10, num_views=6, cd_attention_mid=cfg.cd_attention_mid,
        multiview_attention=cfg.multiview_attention)
    return unet


def _vae(cfg: TinyWonder3DConfig) -> AutoencoderKL:
    n = len(cfg.vae_channels)
    vae: AutoencoderKL = AutoencoderKL(in_channels=3, out_channels=3, down_block_types=("DownEncoderBlock2D",) * n,
                         up_block_types=("UpDecoderBlock2D",) * n, block_out_channels=cfg.vae_channels,
                         layers_per_block=1, latent_channels=4, norm_num_groups=4, sample_size=cfg.image_size)
    return vae


def _image_encoder(cfg: TinyWonder3DConfig) -> CLIPVisionModelWithProjection:
    config = CLIPVisionConfig(hidden_size=16, intermediate_size=32, num_hidden_layers=1, num_attention_heads=2,
                              image_size=cfg.image_size, patch_size=8, projection_dim=cfg.embed_dim)
    return CLIPVisionModelWithProjection(config)


SCHEDULER_CONFIG = {
    "_class_name": "DDIMScheduler", "num_train_timesteps": 1000, "beta_start": 0.00085, "beta_end": 0.012,
    "beta_schedule": "scaled_linear", "trained_betas": None, "clip_sample": False, "set_alpha_to_one": False,
    "steps_offset": 1, "prediction_type": "epsilon", "timestep_spacing": "leading",
}
"""Stable Diffusion's DDIM scheduler config (the one Wonder3D inherits from sd-image-variations)."""


def write_tiny_checkpoint(folder: Path | str, cfg: TinyWonder3DConfig | None = None) -> Path:
    """Write a random tiny Wonder3D checkpoint into ``folder`` (created) and return its path."""
    cfg = cfg or TinyWonder3DConfig()
    root = Path(folder)
    torch.manual_seed(cfg.seed)
    _unet(cfg).save_pretrained(root / "unet")
    _vae(cfg).save_pretrained(root / "vae")
    _image_encoder(cfg).save_pretrained(root / "image_encoder")
    CLIPImageProcessor(size={"shortest_edge": cfg.image_size},
                       crop_size={"height": cfg.image_size, "width": cfg.image_size}).save_pretrained(
        root / "feature_extractor")
    (root / "scheduler").mkdir(parents=True, exist_ok=True)
    (root / "scheduler" / "scheduler_config.json").write_text(json.dumps(SCHEDULER_CONFIG, indent=2))
    return root
