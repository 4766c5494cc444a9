"""Deterministic DDIM sampling that propagates the mean and per-pixel variance of x_t (BayesDiff).

One DDIM step (eta = 0) from t to s < t is ``x_s = A x_t + c eps_t`` with ``A = sqrt(a_s / a_t)``
and ``c = sqrt(1 - a_s) - A sqrt(1 - a_t)``; c is *negative* for s < t. For a linear combination

    E[x_s]   = A E[x_t] + c E[eps_t]
    Var(x_s) = A^2 Var(x_t) + 2 A c Cov(x_t, eps_t) + c^2 Var(eps_t)

exactly, with the plus sign and the signed c (BayesDiff's code; the UnPose paper prints a minus,
which :attr:`DdimUncertaintyConfig.covariance_sign` keeps only for ablation). Per pixel:

1. Draw S samples ``x_t ~ N(E[x_t], Var(x_t))`` (diagonal) and predict eps with its closed-form
   LLLA variance for each (:meth:`LastLayerLaplace.predict_guided`).
2. ``E[eps_t]`` = mean of the mean predictions; ``Var(eps_t)`` = mean of the LLLA variances + variance
   of the mean predictions (law of total variance); ``Cov(x_t, eps_t)`` = sample covariance of the
   x_t samples with the mean predictions (``mc_estimator="plain"``, as in BayesDiff). The default
   ``regression`` estimator uses the known moments of x_t as a control variate: same limits, on a
   toy model about 15x less relative error at S = 20.
3. Steps without Monte Carlo (``mc_every > 1``) predict at E[x_t] and either reuse the per-pixel
   slopes ``Cov / Var(x_t)`` and ``Var_S(eps mean) / Var(x_t)`` of the last Monte-Carlo step
   (``reuse_slope``, a first-order linearisation) or drop both terms (``zero_cov``).
While Var(x_t) is zero (the fixed x_T) the step is exact without sampling.

What this models: the weight uncertainty of every step is independent of the earlier steps' (the
covariance only sees x_t's influence through the mean network), i.e. chains whose last-layer
weights are redrawn at every step -- not one weight draw per chain.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal, NamedTuple

import torch
from tqdm import tqdm

from unpose_core.prior.errors import UncertaintyError
from unpose_core.prior.schedule import DdimStep, NoiseScheduleConfig, TimestepSpacing, ddim_steps

if TYPE_CHECKING:
    from torch import Tensor

    from unpose_core.prior.laplace import LastLayerLaplace

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DdimUncertaintyConfig:
    """DDIM sampling with variance propagation."""

    num_steps: int = 50
    """Number of DDIM steps (the paper: 50)."""
    mc_samples: int = 20
    """Monte-Carlo samples S of x_t per step for Cov(x_t, eps_t) (the paper: 20)."""
    mc_every: int = 1
    """Run the Monte Carlo every k-th step (BayesDiff's skip option); 1 = every step."""
    skip_mode: Literal["reuse_slope", "zero_cov"] = "reuse_slope"
    """What a step without Monte Carlo uses for the x_t-dependent terms, see the module docstring."""
    mc_estimator: Literal["plain", "regression"] = "regression"
    """``plain``: sample means, variance and covariance (BayesDiff, the paper). ``regression``: the
    per-pixel least-squares slope beta of the mean predictions on the x_t samples used as a control
    variate with the known Var(x_t): Cov = beta Var(x_t), Var = beta^2 Var(x_t) + residual variance,
    E = mean - beta (sample mean of x_t - E[x_t]); exact for a denoiser linear in x_t, much less
    Monte-Carlo noise in general."""
    mc_chunk: int = 0
    """Most Monte-Carlo samples per denoiser call (memory bound); 0 = all S at once."""
    guidance_scale: float = 1.0
    """Classifier-free guidance g: eps = eps_u + g (eps_c - eps_u) (= 1 + w); 1 = no guidance."""
    schedule: NoiseScheduleConfig = field(default_factory=NoiseScheduleConfig)
    """Training noise schedule of the denoiser."""
    timestep_spacing: TimestepSpacing = "uniform"
    """DDIM timestep subsequence."""
    steps_offset: int = 0
    """Offset added to the DDIM timesteps."""
    set_alpha_to_one: bool = True
    """The last step lands on alpha-bar = 1 (x_0 itself)."""
    covariance_sign: Literal["plus", "minus"] = "plus"
    """Sign of the covariance term; ``minus`` is the UnPose paper's printed Eq. 3, for ablation only."""
    seed: int = 0
    """Seed of the Monte-Carlo draws when no generator is given."""
    progress: bool = False
    """Show a progress bar over the steps (tqdm, on stderr)."""


@dataclass(frozen=True)
class StepDiagnostics:
    """What happened in one DDIM step (image means of the per-pixel quantities)."""

    index: int
    """Position in the sampling order (0 = the noisiest step)."""
    t: int
    """Timestep of the input x_t."""
    s: int
    """Timestep of the output x_s (-1 = x_0)."""
    coef_x: float
    """A = sqrt(a_s / a_t)."""
    coef_eps: float
    """c (negative)."""
    monte_carlo: bool
    """Whether this step sampled x_t."""
    var_x: float
    """Mean Var(x_t) over pixels."""
    var_eps: float
    """Mean Var(eps_t)."""
    cov: float
    """Mean Cov(x_t, eps_t)."""
    var_next: float
    """Mean Var(x_s)."""
    clamped: int
    """Pixels whose Var(x_s) came out negative (Monte-Carlo noise) and were set to 0."""
    seconds: float
    """Wall time of the step."""


class DdimVarianceResult(NamedTuple):
    """The sampled x_0 with its per-pixel variance."""

    x0_mean: Tensor
    """E[x_0] (B, C, H, W), float32."""
    x0_var: Tensor
    """Var(x_0) (B, C, H, W), float32, >= 0."""
    diagnostics: tuple[StepDiagnostics, ...]
    """One entry per DDIM step."""


def repeat_batch(obj: object, n: int) -> object:
    """Tile the batch dimension of tensors (in tuples, lists, dicts) n times; other objects unchanged.

    The tiling is sample-major (``[c_0 .. c_B-1, c_0 .. c_B-1, ...]``), like the Monte-Carlo batch of
    x_t, so every block of B consecutive items is one sample: a multi-view denoiser that attends
    across the B views of a block (Wonder3D) sees whole view sets.
    """
    if n == 1 or obj is None:
        return obj
    if isinstance(obj, torch.Tensor):
        return obj.repeat(n, *([1] * (obj.dim() - 1))) if obj.dim() > 0 else obj
    if isinstance(obj, (tuple, list)):
        return type(obj)(repeat_batch(o, n) for o in obj)
    if isinstance(obj, dict):
        return {k: repeat_batch(v, n) for k, v in obj.items()}
    return obj


class _Predictor:
    """eps mean and variance with guidance, for batches of 1 .. S tiled copies of the input."""

    def __init__(self, laplace: LastLayerLaplace, cond: object, uncond: object, guidance_scale: float) -> None:
        self.laplace, self.cond, self.uncond, self.g = laplace, cond, uncond, guidance_scale
        self._tiled: dict[int, tuple[object, object]] = {}

    def __call__(self, x: Tensor, t: int, copies: int) -> tuple[Tensor, Tensor]:
        if copies not in self._tiled:
            self._tiled[copies] = (repeat_batch(self.cond, copies), repeat_batch(self.uncond, copies))
        cond, uncond = self._tiled[copies]
        mean, var = self.laplace.predict_guided(x, t, cond, uncond, self.g)
        if mean.shape != x.shape:
            msg = f"eps prediction {tuple(mean.shape)} does not match x_t {tuple(x.shape)}"
            raise UncertaintyError(msg)
        return mean, var


def _monte_carlo(predict: _Predictor, mean: Tensor, var: Tensor, t: int, cfg: DdimUncertaintyConfig,
                 gen: torch.Generator) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Run steps 1-2: return (E eps, Var eps, Cov(x, eps), variance of the mean predictions over x_t)."""
    s_total = cfg.mc_samples
    chunk = cfg.mc_chunk or s_total
    std = var.sqrt()
    xs, eps_m, eps_v = [], [], []
    for start in range(0, s_total, chunk):
        k = min(chunk, s_total - start)
        z = torch.randn((k, *mean.shape), generator=gen, device=gen.device, dtype=torch.float32).to(mean.device)
        x = mean + std * z  # (k, B, C, H, W)
        m, v = predict(x.reshape(-1, *mean.shape[1:]), t, k)
        xs.append(x)
        eps_m.append(m.reshape(x.shape))
        eps_v.append(v.reshape(x.shape))
    x_all, m_all = torch.cat(xs), torch.cat(eps_m)
    llla_var = torch.cat(eps_v).mean(0)
    e_eps = m_all.mean(0)
    if cfg.mc_estimator == "plain":
        var_mean_pred = m_all.var(0, correction=1)
        cov = ((x_all - mean) * (m_all - e_eps)).sum(0) / (s_total - 1)  # unbiased with the known E[x_t]
        return e_eps, llla_var + var_mean_pred, cov, var_mean_pred
    # Control variate: regress the mean predictions on x_t per pixel, use the exact moments of x_t.
    x_bar = x_all.mean(0)
    dx, de = x_all - x_bar, m_all - e_eps
    sxx = dx.square().sum(0)
    beta = torch.where(sxx > 0, (dx * de).sum(0) / sxx.clamp_min(torch.finfo(sxx.dtype).tiny), 0.0)
    resid_var = (de - beta * dx).square().sum(0) / max(s_total - 2, 1)
    var_mean_pred = beta.square() * var + resid_var
    e_eps = e_eps - beta * (x_bar - mean)
    return e_eps, llla_var + var_mean_pred, beta * var, var_mean_pred


def ddim_sample_with_variance(laplace: LastLayerLaplace, x_T: Tensor, cond: object = None,
                              cfg: DdimUncertaintyConfig | None = None, generator: torch.Generator | None = None,
                              uncond: object = None) -> DdimVarianceResult:
    """Deterministic DDIM from a fixed x_T, with the per-pixel epistemic variance of every x_t.

    Args:
        laplace: The denoiser with its last-layer Laplace posterior.
        x_T: Initial noise (B, C, H, W); its variance is zero.
        cond: Conditioning of the denoiser (tensors in it are tiled along dim 0 for the samples).
        cfg: Sampling options (defaults: 50 steps, S = 20).
        generator: Source of the Monte-Carlo draws (on any device); default: a CPU generator
            seeded with ``cfg.seed``.
        uncond: Unconditional conditioning, used when ``cfg.guidance_scale != 1``.

    Returns:
        (x0_mean, x0_var, per-step diagnostics), all on x_T's device.

    Raises:
        UncertaintyError: On invalid options or an eps prediction of another shape than x_t.

    """
    cfg = cfg or DdimUncertaintyConfig()
    if cfg.mc_samples < 2 or cfg.mc_every < 1 or cfg.mc_chunk < 0:
        msg = f"need mc_samples >= 2, mc_every >= 1, mc_chunk >= 0; got {cfg}"
        raise UncertaintyError(msg)
    gen = generator if generator is not None else torch.Generator().manual_seed(cfg.seed)
    steps = ddim_steps(cfg.schedule, cfg.num_steps, cfg.timestep_spacing, cfg.steps_offset, cfg.set_alpha_to_one)
    sign = 1.0 if cfg.covariance_sign == "plus" else -1.0
    predict = _Predictor(laplace, cond, uncond, cfg.guidance_scale)
    mean = x_T.detach().float()
    var = torch.zeros_like(mean)
    slope: tuple[Tensor, Tensor] | None = None  # (Cov / Var x, Var_S(eps mean) / Var x) of the last MC step
    since_mc = 0
    diags = []
    with torch.no_grad():
        for i, step in enumerate(tqdm(steps, desc="ddim+variance", disable=not cfg.progress)):
            tic = time.perf_counter()
            var_x = float(var.mean())
            random_x = bool((var > 0).any())
            mc = random_x and (slope is None or since_mc + 1 >= cfg.mc_every)
            if mc:
                e_eps, var_eps, cov, var_pred = _monte_carlo(predict, mean, var, step.t, cfg, gen)
                safe = torch.where(var > 0, var, torch.ones_like(var))
                slope = (torch.where(var > 0, cov / safe, 0.0), torch.where(var > 0, var_pred / safe, 0.0))
                since_mc = 0
            else:
                e_eps, var_eps = predict(mean, step.t, 1)
                cov = torch.zeros_like(var)
                if random_x and slope is not None and cfg.skip_mode == "reuse_slope":
                    cov = slope[0] * var
                    var_eps = var_eps + slope[1] * var
                since_mc += random_x
            mean, var, clamped = _ddim_update(step, mean, var, e_eps, var_eps, cov, sign)
            diags.append(StepDiagnostics(
                index=i, t=step.t, s=step.s, coef_x=step.coef_x, coef_eps=step.coef_eps, monte_carlo=mc,
                var_x=var_x, var_eps=float(var_eps.mean()),
                cov=float(cov.mean()), var_next=float(var.mean()), clamped=clamped,
                seconds=time.perf_counter() - tic))
            log.debug("ddim step %d/%d t=%d mc=%s mean Var(x)=%.3g", i + 1, len(steps), step.t, mc, diags[-1].var_next)
    return DdimVarianceResult(mean, var, tuple(diags))


def _ddim_update(step: DdimStep, mean: Tensor, var: Tensor, e_eps: Tensor, var_eps: Tensor, cov: Tensor,
                 sign: float) -> tuple[Tensor, Tensor, int]:
    """Moments of x_s = A x_t + c eps_t; returns (E x_s, Var x_s clamped at 0, number clamped)."""
    a, c = step.coef_x, step.coef_eps
    new_mean = a * mean + c * e_eps
    new_var = a * a * var + sign * 2.0 * a * c * cov + c * c * var_eps
    negative = new_var < 0
    return new_mean, new_var.clamp_min(0.0), int(negative.sum())
