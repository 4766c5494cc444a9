"""Multi-view diffusion prior: the pixel-wise epistemic uncertainty engine (last-layer Laplace + DDIM).

The engine is generic over any epsilon-predicting denoiser whose final operation is a ``Conv2d``:
:func:`fit_last_layer_laplace` fits a diagonal Laplace posterior over that layer,
:meth:`LastLayerLaplace.predict` gives eps with its closed-form per-pixel variance, and
:func:`ddim_sample_with_variance` propagates mean and variance through deterministic DDIM.
"""

from __future__ import annotations

from unpose_core.prior.ddim import (
    DdimUncertaintyConfig,
    DdimVarianceResult,
    StepDiagnostics,
    ddim_sample_with_variance,
)
from unpose_core.prior.errors import PriorError, UncertaintyError
from unpose_core.prior.laplace import (
    FittingBatch,
    LaplaceConfig,
    LaplacePosterior,
    LastLayerLaplace,
    fit_last_layer_laplace,
)
from unpose_core.prior.posterior_io import load_posterior, save_posterior
from unpose_core.prior.schedule import DdimStep, NoiseScheduleConfig, alphas_cumprod, ddim_steps

__all__ = [
    "DdimStep",
    "DdimUncertaintyConfig",
    "DdimVarianceResult",
    "FittingBatch",
    "LaplaceConfig",
    "LaplacePosterior",
    "LastLayerLaplace",
    "NoiseScheduleConfig",
    "PriorError",
    "StepDiagnostics",
    "UncertaintyError",
    "alphas_cumprod",
    "ddim_sample_with_variance",
    "ddim_steps",
    "fit_last_layer_laplace",
    "load_posterior",
    "save_posterior",
]
