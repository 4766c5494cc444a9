"""Wonder3D's UNet as the uncertainty engine's denoiser ``model(x_t, t, cond) -> eps``.

The engine (:mod:`unpose_core.prior.laplace`, :mod:`unpose_core.prior.ddim`) passes ``cond`` through
unchanged and, for its Monte-Carlo batches, tiles the tensors of a dict along dim 0 sample-major
(:func:`unpose_core.prior.ddim.repeat_batch`). So the condition is a plain dict of per-image tensors
(:class:`Wonder3DCond`), and a batch of B = S x 12 images is S whole view sets, each laid out
``[normal views 0..5, colour views 0..5]``. The wrapper concatenates the conditioning-image latent to
x_t as extra input channels and calls the UNet, whose last operation, ``conv_out`` (320 -> 4, 3x3 in
Wonder3D), stays the last operation of the wrapper: :data:`LAST_LAYER` is the engine's last layer.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, TypedDict

import torch
from torch import nn

from unpose_core.prior.wonder3d.errors import Wonder3DError

if TYPE_CHECKING:
    from torch import Tensor

    from unpose_core.prior.wonder3d.unet import UNetMV2DConditionModel

LAST_LAYER = "unet.conv_out"
"""Name of the denoiser's last ``Conv2d`` for :func:`unpose_core.prior.fit_last_layer_laplace`."""


class Wonder3DCond(TypedDict):
    """Per-image conditioning of the UNet; every tensor has the batch size of x_t."""

    image_latents: Tensor
    """(B, 4, h, w) VAE latent of the input image (zeros for the unconditional branch)."""
    image_embeds: Tensor
    """(B, 1, D) CLIP image embedding of the input image, cross-attention context (zeros: unconditional)."""
    camera_embeds: Tensor
    """(B, 10) camera/task embedding (class labels of the projection class embedding)."""


class Wonder3DDenoiser(nn.Module):
    """``forward(x_t, t, cond)`` = eps prediction of Wonder3D's UNet for whole view sets."""

    def __init__(self, unet: UNetMV2DConditionModel) -> None:
        """Wrap ``unet`` (its ``conv_out`` is then ``self.unet.conv_out``)."""
        super().__init__()
        self.unet = unet

    def forward(self, x_t: Tensor, t: Tensor, cond: Wonder3DCond) -> Tensor:
        """Predict eps.

        Args:
            x_t: (B, 4, h, w) noisy latents, B a multiple of the view-set size (12).
            t: (B,) int64 training timesteps.
            cond: Conditioning with batch size B.

        Returns:
            (B, 4, h, w) eps prediction, the output of ``unet.conv_out``.

        Raises:
            Wonder3DError: If the batch is not whole view sets or the condition's batch differs.

        """
        b = x_t.shape[0]
        if b % self.unet.view_set_size:
            msg = f"batch of {b} latents is not a whole number of view sets of {self.unet.view_set_size}"
            raise Wonder3DError(msg)
        sizes = {k: cond[k].shape[0] for k in ("image_latents", "image_embeds", "camera_embeds")}
        if any(s != b for s in sizes.values()):
            msg = f"condition batch sizes {sizes} differ from the {b} latents"
            raise Wonder3DError(msg)
        dtype = self.unet.conv_in.weight.dtype
        sample = torch.cat([x_t.to(dtype), cond["image_latents"].to(dtype)], dim=1)
        out = self.unet(sample, t, encoder_hidden_states=cond["image_embeds"].to(dtype),
                        class_labels=cond["camera_embeds"].to(dtype), return_dict=False)
        return out[0]  # type: ignore[no-any-return]


def view_set_condition(image_latent: Tensor, image_embed: Tensor, camera_embeds: Tensor,
                       unconditional: bool = False) -> Wonder3DCond:
    """Build the condition of one view set from the input image's latent and embedding.

    Args:
        image_latent: (1, 4, h, w) latent of the input image.
        image_embed: (1, 1, D) CLIP embedding of the input image.
        camera_embeds: (12, 10) from :func:`unpose_core.prior.wonder3d.cameras.camera_embeddings`.
        unconditional: Zero the latent and the embedding (Wonder3D's classifier-free guidance branch).

    Returns:
        The condition, every tensor with batch 12 on the latent's device.

    """
    n = camera_embeds.shape[0]
    latents = image_latent.expand(n, -1, -1, -1)
    embeds = image_embed.expand(n, -1, -1)
    if unconditional:
        latents, embeds = torch.zeros_like(latents), torch.zeros_like(embeds)
    return Wonder3DCond(image_latents=latents.contiguous(), image_embeds=embeds.contiguous(),
                        camera_embeds=camera_embeds.to(image_latent.device))
