"""Noise schedules of DDPM training and the deterministic DDIM (eta = 0) step coefficients.

Conventions: ``a_t`` is the cumulative product alpha-bar of the training schedule at integer
timestep ``t`` (0-based, ``a_0`` close to 1); the forward process is
``x_t = sqrt(a_t) x_0 + sqrt(1 - a_t) eps``. A DDIM step goes from ``t`` to an earlier ``s`` and
``a_{-1} = 1`` stands for the clean sample (``set_alpha_to_one``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch

from unpose_core.prior.errors import UncertaintyError

TimestepSpacing = Literal["uniform", "linspace"]


@dataclass(frozen=True)
class NoiseScheduleConfig:
    """The training noise schedule (DDPM)."""

    num_train_timesteps: int = 1000
    """Number of training timesteps T (t = 0 .. T-1)."""
    beta_start: float = 1e-4
    """beta at t = 0 (DDPM: 1e-4; Stable Diffusion / Wonder3D: 0.00085 with ``scaled_linear``)."""
    beta_end: float = 0.02
    """beta at t = T-1 (DDPM: 0.02; Stable Diffusion / Wonder3D: 0.012 with ``scaled_linear``)."""
    beta_schedule: Literal["linear", "scaled_linear"] = "linear"
    """``linear`` in beta (DDPM) or linear in sqrt(beta) (Stable Diffusion)."""


@dataclass(frozen=True)
class DdimStep:
    """One deterministic DDIM step x_t -> x_s, written ``x_s = coef_x * x_t + coef_eps * eps_t``."""

    t: int
    """Timestep of the input ``x_t``."""
    s: int
    """Timestep of the output ``x_s`` (-1 for the clean sample when alpha-bar is set to one)."""
    a_t: float
    """alpha-bar at t."""
    a_s: float
    """alpha-bar at s."""
    coef_x: float
    """sqrt(a_s / a_t) (> 1 for s < t)."""
    coef_eps: float
    """c = sqrt(1 - a_s) - sqrt(a_s / a_t) sqrt(1 - a_t) (< 0 for s < t)."""


def alphas_cumprod(cfg: NoiseScheduleConfig) -> torch.Tensor:
    """alpha-bar for every training timestep, float64, shape (T,)."""
    n = cfg.num_train_timesteps
    if n < 1 or not 0.0 < cfg.beta_start <= cfg.beta_end < 1.0:
        msg = f"invalid noise schedule {cfg}"
        raise UncertaintyError(msg)
    if cfg.beta_schedule == "linear":
        betas = torch.linspace(cfg.beta_start, cfg.beta_end, n, dtype=torch.float64)
    else:
        betas = torch.linspace(math.sqrt(cfg.beta_start), math.sqrt(cfg.beta_end), n, dtype=torch.float64) ** 2
    return torch.cumprod(1.0 - betas, dim=0)


def ddim_timesteps(num_steps: int, num_train_timesteps: int, spacing: TimestepSpacing = "uniform",
                   steps_offset: int = 0) -> list[int]:
    """Return the DDIM subsequence of training timesteps, in sampling order (descending).

    Args:
        num_steps: Number of DDIM steps.
        num_train_timesteps: T of the training schedule.
        spacing: ``uniform``: 0, k, 2k, ... with k = T // num_steps (DDIM paper, BayesDiff);
            ``linspace``: round(linspace(0, T - 1, num_steps)) (includes T - 1).
        steps_offset: Added to every timestep (Stable Diffusion uses 1 with ``uniform``).

    Returns:
        Descending list of ``num_steps`` distinct timesteps.

    """
    if not 1 <= num_steps <= num_train_timesteps:
        msg = f"num_steps must be in [1, {num_train_timesteps}], got {num_steps}"
        raise UncertaintyError(msg)
    if spacing == "uniform":
        stride = num_train_timesteps // num_steps
        seq = [i * stride + steps_offset for i in range(num_steps)]
    else:
        seq = [round(i * (num_train_timesteps - 1) / max(num_steps - 1, 1)) + steps_offset for i in range(num_steps)]
    if seq[-1] >= num_train_timesteps or seq[0] < 0:
        msg = f"steps_offset {steps_offset} pushes timesteps out of [0, {num_train_timesteps})"
        raise UncertaintyError(msg)
    return seq[::-1]


def ddim_steps(schedule: NoiseScheduleConfig, num_steps: int, spacing: TimestepSpacing = "uniform",
               steps_offset: int = 0, set_alpha_to_one: bool = True) -> list[DdimStep]:
    """Return the DDIM (eta = 0) steps from the noisiest timestep down to the clean sample.

    Args:
        schedule: Training noise schedule.
        num_steps: Number of DDIM steps (= denoiser evaluations).
        spacing: Timestep spacing, see :func:`ddim_timesteps`.
        steps_offset: Offset added to the timesteps.
        set_alpha_to_one: The last step ends at alpha-bar = 1 (the clean x_0, DDIM / BayesDiff);
            otherwise at alpha-bar of timestep 0 (diffusers ``set_alpha_to_one=False``).

    Returns:
        One :class:`DdimStep` per denoiser evaluation, in sampling order.

    """
    abar = alphas_cumprod(schedule)
    seq = ddim_timesteps(num_steps, schedule.num_train_timesteps, spacing, steps_offset)
    steps = []
    for i, t in enumerate(seq):
        s = seq[i + 1] if i + 1 < len(seq) else -1
        a_t = float(abar[t])
        a_s = float(abar[s]) if s >= 0 else (1.0 if set_alpha_to_one else float(abar[0]))
        coef_x = math.sqrt(a_s / a_t)
        coef_eps = math.sqrt(1.0 - a_s) - coef_x * math.sqrt(1.0 - a_t)
        steps.append(DdimStep(t=t, s=s, a_t=a_t, a_s=a_s, coef_x=coef_x, coef_eps=coef_eps))
    return steps
