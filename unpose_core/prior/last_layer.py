"""The denoiser split into features phi and its last convolution, and the conv algebra on it.

For a last layer ``eps = conv(phi, W) + b`` the output is linear in (W, b); the Jacobian of
``eps_o(p)`` with respect to ``W[o, i, kh, kw]`` is the input patch ``phi_patch(p)[i, kh, kw]``.
Hence, with a diagonal Gaussian over (W, b):

* the GGN diagonal of a squared loss is ``sum_p phi_patch(p)^2`` = the weight gradient of a conv of
  ``phi^2`` against an all-ones output (:func:`sum_sq_patches`), identical for every output channel;
* the predictive variance is ``conv(phi^2, var_W) + var_b`` (:func:`conv_variance`), because the
  squared patch of ``phi`` is the patch of ``phi^2`` (padding copies values, so it commutes with
  squaring).
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import nn

from unpose_core.prior.errors import UncertaintyError

if TYPE_CHECKING:
    from collections.abc import Iterator

    from torch import Tensor


@dataclass(frozen=True)
class ConvSpec:
    """The geometry of a ``Conv2d`` last layer, stored with a fitted posterior."""

    in_channels: int
    out_channels: int
    kernel_size: tuple[int, int]
    stride: tuple[int, int]
    padding: tuple[int, int, int, int]
    """Explicit (left, right, top, bottom) padding, as ``F.pad`` takes it."""
    dilation: tuple[int, int]
    groups: int
    padding_mode: str
    """``zeros``, ``reflect``, ``replicate`` or ``circular``."""

    @classmethod
    def of(cls, layer: nn.Conv2d) -> ConvSpec:
        """Read the spec of a ``Conv2d`` (``padding='same'`` resolved to explicit amounts)."""
        kh, kw = layer.kernel_size
        dh, dw = layer.dilation
        if isinstance(layer.padding, str):
            if layer.padding == "valid":
                pad = (0, 0, 0, 0)
            else:  # "same": total dilation * (k - 1), the extra pixel on the right / bottom like torch
                th, tw = dh * (kh - 1), dw * (kw - 1)
                pad = (tw // 2, tw - tw // 2, th // 2, th - th // 2)
        else:
            ph, pw = layer.padding
            pad = (pw, pw, ph, ph)
        return cls(in_channels=layer.in_channels, out_channels=layer.out_channels, kernel_size=(kh, kw),
                   stride=(layer.stride[0], layer.stride[1]), padding=pad, dilation=(dh, dw),
                   groups=layer.groups, padding_mode=layer.padding_mode)


def resolve_last_layer(model: nn.Module, layer: str | nn.Conv2d | None) -> tuple[str, nn.Conv2d]:
    """Find the last convolution of ``model``.

    Args:
        model: The denoiser.
        layer: A dotted module name, the module itself, or None for the last ``Conv2d`` registered
            in ``model`` (module order, which is usually but not always the call order).

    Returns:
        (name, module).

    Raises:
        UncertaintyError: If the layer is missing, not a ``Conv2d`` or not a submodule of ``model``.

    """
    named = dict(model.named_modules())
    if layer is None:
        convs = [(n, m) for n, m in named.items() if isinstance(m, nn.Conv2d)]
        if not convs:
            msg = "the model has no Conv2d layer to use as last layer"
            raise UncertaintyError(msg)
        return convs[-1]
    if isinstance(layer, str):
        if layer not in named:
            msg = f"no submodule named {layer!r} in the model"
            raise UncertaintyError(msg)
        module = named[layer]
        name = layer
    else:
        module = layer
        names = [n for n, m in named.items() if m is layer]
        if not names:
            msg = "the given last layer is not a submodule of the model"
            raise UncertaintyError(msg)
        name = names[0]
    if not isinstance(module, nn.Conv2d):
        msg = f"last layer {name!r} is a {type(module).__name__}, not a Conv2d"
        raise UncertaintyError(msg)
    return name, module


@contextmanager
def _capture_input(layer: nn.Module) -> Iterator[list[Tensor]]:
    captured: list[Tensor] = []

    def hook(_module: nn.Module, args: tuple[Tensor, ...]) -> None:
        captured.append(args[0].detach())

    handle = layer.register_forward_pre_hook(hook)
    try:
        yield captured
    finally:
        handle.remove()


def run_features(model: nn.Module, layer: nn.Conv2d, x_t: Tensor, t: Tensor, cond: object) -> tuple[Tensor, object]:
    """Run ``model(x_t, t, cond)`` without gradients and capture the input of its last layer.

    Returns:
        (phi, model output): phi of shape (B, C_in, H', W') in the model's dtype.

    Raises:
        UncertaintyError: If the last layer is not called exactly once.

    """
    with torch.no_grad(), _capture_input(layer) as captured:
        out = model(x_t, t, cond)
    if len(captured) != 1:
        msg = f"the last layer ran {len(captured)} times in one forward pass (expected once)"
        raise UncertaintyError(msg)
    return captured[0], out


def model_output_tensor(out: object) -> Tensor | None:
    """Return the prediction tensor of a model output: the tensor itself or its ``sample`` (diffusers)."""
    if isinstance(out, torch.Tensor):
        return out
    sample = getattr(out, "sample", None)
    return sample if isinstance(sample, torch.Tensor) else None


def _pad(spec: ConvSpec, x: Tensor) -> Tensor:
    if not any(spec.padding):
        return x
    mode = "constant" if spec.padding_mode == "zeros" else spec.padding_mode
    return F.pad(x, spec.padding, mode=mode)


def conv_apply(spec: ConvSpec, x: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
    """Apply the last layer's convolution with other weights (its padding mode and amounts)."""
    return F.conv2d(_pad(spec, x), weight, bias, stride=spec.stride, dilation=spec.dilation, groups=spec.groups)


def conv_variance(spec: ConvSpec, phi: Tensor, var_w: Tensor, var_b: Tensor) -> Tensor:
    """Closed-form predictive variance ``conv(phi^2, var_W) + var_b`` of a diagonal Gaussian conv.

    Args:
        spec: The layer geometry.
        phi: Features (B, C_in, H, W).
        var_w: Posterior variance of the weights, the layer's weight shape (or its first channels).
        var_b: Posterior variance of the bias, (C_out,).

    Returns:
        Per-pixel variance (B, C_out, H', W'), float32 or wider.

    """
    return conv_apply(spec, phi * phi, var_w, var_b)


def sum_sq_patches(spec: ConvSpec, phi: Tensor) -> tuple[Tensor, int]:
    """``sum_{b, p} phi_patch(p)[i, kh, kw]^2`` broadcast to the weight shape, and the output count.

    This is the weight gradient of ``sum(conv(phi^2, W))``, computed with one autograd call; the
    result is the same for every output channel (of a group), which is what the GGN of a squared
    loss gives for a linear last layer.

    Returns:
        (sums shaped like the weight (C_out, C_in / groups, kh, kw), number of output pixels
        B * H' * W' per output channel, i.e. the bias GGN).

    """
    shape = (spec.out_channels, spec.in_channels // spec.groups, *spec.kernel_size)
    probe = torch.zeros(shape, dtype=phi.dtype, device=phi.device, requires_grad=True)
    with torch.enable_grad():
        out = conv_apply(spec, (phi * phi).detach(), probe, None)
        (grad,) = torch.autograd.grad(out.sum(), probe)
    return grad, out.shape[0] * out.shape[2] * out.shape[3]


def per_sample_weight_grads(spec: ConvSpec, phi: Tensor, grad_out: Tensor) -> tuple[Tensor, Tensor]:
    """Per-sample gradients of ``sum(grad_out * conv(phi, W) + b)`` w.r.t. (W, b).

    Args:
        spec: The layer geometry.
        phi: Features (B, C_in, H, W).
        grad_out: Output cotangent (B, C_out, H', W') (e.g. the residual of a squared loss).

    Returns:
        (weight grads (B, *weight shape), bias grads (B, C_out)).

    """
    shape = (spec.out_channels, spec.in_channels // spec.groups, *spec.kernel_size)
    probe = torch.zeros(shape, dtype=phi.dtype, device=phi.device, requires_grad=True)
    grads = []
    with torch.enable_grad():
        for i in range(phi.shape[0]):
            out = conv_apply(spec, phi[i:i + 1].detach(), probe, None)
            grads.append(torch.autograd.grad((out * grad_out[i:i + 1]).sum(), probe)[0])
    return torch.stack(grads), grad_out.sum(dim=(2, 3))


def check_is_final(layer_out: Tensor, model_out: object, name: str) -> None:
    """Raise if the model's prediction is not the last layer's output (up to float tolerance).

    Raises:
        UncertaintyError: If the model output is a tensor that differs from ``layer_out``.

    """
    ref = model_output_tensor(model_out)
    if ref is None:
        return
    n = ref.shape[1] if ref.dim() == layer_out.dim() else -1
    same = ref.shape[0] == layer_out.shape[0] and ref.shape[2:] == layer_out.shape[2:] and 0 < n <= layer_out.shape[1]
    if same:
        a, b = ref.float(), layer_out[:, :n].float()
        tol = 1e-3 if ref.dtype in (torch.float32, torch.float64) else 2e-2  # half precision models
        same = bool(torch.allclose(a, b, rtol=tol, atol=0.1 * tol * (1.0 + float(b.abs().max()))))
    if not same:
        msg = (f"the model's output is not the output of last layer {name!r}: the Laplace engine needs "
               "the conv to be the final operation (wrap the model so that it returns eps)")
        raise UncertaintyError(msg)
