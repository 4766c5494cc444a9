"""Fitting the last-layer Laplace posterior of Wonder3D's UNet with the generic engine.

Wonder3D is trained with one timestep per *view set* (all 12 images of a generation share the noise
level, which the multi-view attention relies on), while
:func:`unpose_core.prior.fit_last_layer_laplace` draws one t per batch item. So each draw is one
engine call on one view set with ``t_min = t_max = t`` (t drawn here, uniformly in the configured
range), and the curvatures of the calls are summed (:func:`merge_posteriors`): the diagonal GGN / EF
of a sum of losses is the sum of the per-draw curvatures.

Fitting data: the clean latents x_0 of the 12 target views of an input image -- encoded ground-truth
renders when available, otherwise the model's own DDIM sample (the GGN depends on the data only
through the features at x_t, so samples from the model are a reasonable stand-in for renders; the
EF and a maximum-likelihood sigma do depend on the residuals and are then optimistic).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import torch

from unpose_core.prior.laplace import FittingBatch, LaplaceConfig, LaplacePosterior, fit_last_layer_laplace
from unpose_core.prior.wonder3d.errors import Wonder3DError

if TYPE_CHECKING:
    from collections.abc import Iterable, Sequence

    from torch import Tensor, nn

    from unpose_core.interfaces import UInt8Array
    from unpose_core.prior.wonder3d.denoiser import Wonder3DCond

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Wonder3DFittingSample:
    """One input view for the Laplace fit, optionally with the ground truth of its 6 + 6 views."""

    rgb: UInt8Array
    """(H, W, 3) uint8 crop of the object, as given to :meth:`Wonder3DPrior.generate`."""
    mask: object
    """(H, W) bool object mask."""
    target_normals: UInt8Array | None = None
    """(6, R, R, 3) uint8 normal images in Wonder3D's encoding (input-view OpenGL frame, white
    background), views in :data:`~unpose_core.prior.wonder3d.cameras.VIEW_NAMES` order; None = use the
    model's own sample."""
    target_colors: UInt8Array | None = None
    """(6, R, R, 3) uint8 colour images on white; None = use the model's own sample."""


def merge_posteriors(posteriors: Sequence[LaplacePosterior], cfg: LaplaceConfig) -> LaplacePosterior:
    """Sum the curvatures of posteriors fitted on disjoint draws of the same layer.

    Args:
        posteriors: Fits of the same layer (same MAP and spec), each on its own draws.
        cfg: The fitting options (prior precision; ``noise_std`` None pools the ML estimates:
            ``sigma^2 = sum_k n_k sigma_k^2 / sum_k n_k``, n_k the draws of fit k).

    Raises:
        Wonder3DError: If the list is empty or the fits are of different layers.

    """
    if not posteriors:
        msg = "no posteriors to merge (empty fitting set)"
        raise Wonder3DError(msg)
    first = posteriors[0]
    if any(p.layer_name != first.layer_name or p.spec != first.spec or p.hessian != first.hessian
           for p in posteriors):
        msg = "posteriors of different layers or curvature kinds cannot be merged"
        raise Wonder3DError(msg)
    n = sum(p.num_samples for p in posteriors)
    noise_std = cfg.noise_std if cfg.noise_std is not None else math.sqrt(
        sum(p.num_samples * p.noise_std**2 for p in posteriors) / n)
    return replace(first, curvature_w=sum((p.curvature_w for p in posteriors), torch.zeros_like(first.curvature_w)),
                   curvature_b=sum((p.curvature_b for p in posteriors), torch.zeros_like(first.curvature_b)),
                   num_samples=n, noise_std=noise_std, prior_precision=cfg.prior_precision)


def fit_view_sets(denoiser: nn.Module, last_layer: str, view_sets: Iterable[tuple[Tensor, Wonder3DCond]],
                  cfg: LaplaceConfig) -> LaplacePosterior:
    """Fit the diagonal last-layer Laplace posterior with one timestep per view set and draw.

    Args:
        denoiser: :class:`~unpose_core.prior.wonder3d.denoiser.Wonder3DDenoiser`.
        last_layer: Its last layer's name.
        view_sets: (x0 (12, 4, h, w) clean latents, condition of that view set) pairs.
        cfg: Fitting options; ``schedule`` must be the checkpoint's training schedule;
            ``draws_per_batch`` draws of (t, eps) are made per view set.

    Returns:
        The merged posterior.

    """
    gen = torch.Generator().manual_seed(cfg.seed)
    t_max = cfg.schedule.num_train_timesteps - 1 if cfg.t_max is None else cfg.t_max
    fits: list[LaplacePosterior] = []
    for x0, cond in view_sets:
        for _ in range(cfg.draws_per_batch):
            t = int(torch.randint(cfg.t_min, t_max + 1, (1,), generator=gen))
            seed = int(torch.randint(0, 2**31 - 1, (1,), generator=gen))
            call = replace(cfg, t_min=t, t_max=t, draws_per_batch=1, seed=seed,
                           check_last_layer=cfg.check_last_layer and not fits)
            fits.append(fit_last_layer_laplace(denoiser, last_layer, [FittingBatch(x0, cond)], call).posterior)
            log.debug("laplace draw %d at t=%d", len(fits), t)
    merged = merge_posteriors(fits, cfg)
    log.info("wonder3d laplace: %d view-set draws, %d images, sigma %.4f", len(fits), merged.num_samples,
             merged.noise_std)
    return merged
