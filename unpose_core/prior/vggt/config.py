"""Sizes of VGGT (Wang et al., CVPR 2025) and of a tiny variant for tests."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch

DType = Literal["auto", "float32", "float16", "bfloat16"]


@dataclass(frozen=True)
class VggtConfig:
    """Architecture of VGGT; the defaults are the released ``facebook/VGGT-1B``.

    The aggregator is a DINOv2 ViT-L/14 with register tokens (the "patch embed") followed by ``depth``
    pairs of frame-wise and global attention blocks; the heads read its intermediate tokens.
    """

    img_size: int = 518
    """Training image side; sets the size of the backbone's position embedding (``(img_size / patch)^2``)."""
    patch_size: int = 14
    embed_dim: int = 1024
    """Token width of the backbone and the aggregator (the heads see ``2 * embed_dim``)."""
    depth: int = 24
    """Frame + global block pairs of the aggregator."""
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4
    backbone_depth: int = 24
    """Blocks of the DINOv2 backbone (ViT-L: 24, same width and heads as the aggregator)."""
    backbone_heads: int = 16
    rope_freq: float = 100.0
    """Base frequency of the 2-D rotary embedding of the aggregator's attention."""
    init_values: float = 0.01
    """LayerScale init of the aggregator and camera-head blocks (the backbone's is 1.0)."""
    dpt_features: int = 256
    """Channels of the DPT heads' fusion layers."""
    dpt_out_channels: tuple[int, int, int, int] = (256, 512, 1024, 1024)
    dpt_layers: tuple[int, int, int, int] = (4, 11, 17, 23)
    """Aggregator blocks whose tokens the DPT heads read."""
    camera_trunk_depth: int = 4
    camera_heads: int = 16
    camera_iterations: int = 4
    """Refinement iterations of the camera head."""
    point_head: bool = True
    """Build the point head (in the checkpoint; needed for strict loading)."""

    @classmethod
    def tiny(cls) -> VggtConfig:
        """A 0.34 M-parameter VGGT with the real structure (every module, smaller sizes), for tests."""
        return cls(img_size=56, embed_dim=32, depth=4, num_heads=2, backbone_depth=2, backbone_heads=2,
                   dpt_features=16, dpt_out_channels=(8, 16, 16, 32), dpt_layers=(0, 1, 2, 3),
                   camera_trunk_depth=1, camera_heads=2, camera_iterations=2)

    def validate(self) -> None:
        """Raise ``ValueError`` on sizes the architecture cannot take."""
        head_dim = self.embed_dim // self.num_heads
        if self.embed_dim % self.num_heads or head_dim % 4:
            msg = f"embed_dim / num_heads must be a multiple of 4 (2-D RoPE), got {self.embed_dim} / {self.num_heads}"
            raise ValueError(msg)
        if self.img_size % self.patch_size:
            msg = f"img_size {self.img_size} is not a multiple of patch_size {self.patch_size}"
            raise ValueError(msg)
        if max(self.dpt_layers) >= self.depth:
            msg = f"dpt_layers {self.dpt_layers} need depth > {max(self.dpt_layers)}"
            raise ValueError(msg)


def torch_device(device: str) -> torch.device:
    """``auto`` = CUDA when present, else the CPU; otherwise a torch device string."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def torch_dtype(dtype: DType, device: torch.device) -> torch.dtype:
    """``auto`` = bfloat16 on CUDA that supports it (the dtype VGGT was run in), else float32."""
    if dtype == "auto":
        cuda_bf16 = device.type == "cuda" and torch.cuda.is_bf16_supported()
        return torch.bfloat16 if cuda_bf16 else torch.float32
    return {"float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16}[dtype]
