"""Differentiable front-to-back alpha compositing over a packed pair list, with a hand-written backward.

For pairs ``k`` of one pixel in depth order: ``w_k = alpha_k T_k`` with
``T_k = prod_{j<k} (1 - alpha_j) = exp(sum_{j<k} log(1 - alpha_j))``; outputs are
``sum_k w_k f_k`` for per-Gaussian features ``f`` (F of them, e.g. r, g, b, z) and, as the last
channel, the silhouette ``sum_k w_k``.
Backward, with ``g_k = dL/dout . (f_k, 1)``:
``dL/dalpha_k = g_k T_k - (sum_{j>k} g_j w_j) / (1 - alpha_k)``.
Both prefix (forward) and suffix (backward) sums are segment-wise cumulative sums computed in float64
over the whole list (a global cumsum minus its value at the segment's start), so precision does not
degrade with the number of pairs.

The pair list defines the support: every listed pair contributes (the cutoff ellipse, ``alpha_min``
and the transmittance cut are applied when the list is built), so a fresh list reproduces the
reference exactly and a reused one varies smoothly with the parameters. CPU notes: masks are never
multiplied into float tensors (mixed-dtype kernels are ~4x slower than same-dtype ones) and no
``torch.where`` is used on pair-sized tensors (~10x slower than arithmetic).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch

if TYPE_CHECKING:
    from torch import Tensor

    from unpose_core.gaussians.backend import RenderSettings
    from unpose_core.gaussians.pairs import PairList


def log_transmittance(alpha: Tensor, seg_id: Tensor, seg_first: Tensor) -> tuple[Tensor, Tensor]:
    """Per pair, ``log T`` before it within its pixel and ``log(1 - alpha)``, both in alpha's dtype.

    The running sum is accumulated in float64 over the whole list and its value at each segment's
    start subtracted; the per-segment results are small, so they are returned in alpha's dtype.
    """
    # log(1 - a) rather than log1p(-a): vectorised on CPU (4x faster); alpha >= 1/255 keeps it accurate.
    log1m = torch.log(1.0 - alpha)
    log1m_d = log1m.to(torch.float64)
    excl = log1m_d.cumsum(0).sub_(log1m_d)  # exclusive running sum over the whole list
    base = excl.index_select(0, seg_first).index_select(0, seg_id)
    return excl.sub_(base).to(alpha.dtype), log1m


def _segment_suffix(h: Tensor, seg_id: Tensor, seg_last: Tensor) -> Tensor:
    """Per pair, ``sum_{j>k, same pixel} h_j`` (float64 accumulation)."""
    incl = h.to(torch.float64).cumsum(0)
    total = incl.index_select(0, seg_last).index_select(0, seg_id)
    return total.sub_(incl).to(h.dtype)


class _Composite(torch.autograd.Function):
    """Autograd function: per-Gaussian 2D parameters and F features -> (F + 1, H*W) images."""

    @staticmethod
    def forward(ctx: Any, u: Tensor, v: Tensor, ca: Tensor, cb: Tensor, cc: Tensor,  # noqa: ANN401
                opacity: Tensor, feats: Tensor, pairs: PairList, settings: RenderSettings) -> Tensor:
        g, pix = pairs.gaussian, pairs.pixel
        dx = pairs.px.to(u.dtype) - u.index_select(0, g)
        dy = pairs.py.to(u.dtype) - v.index_select(0, g)
        a_g, b_g, c_g = ca.index_select(0, g), cb.index_select(0, g), cc.index_select(0, g)
        # q = a dx^2 + 2 b dx dy + c dy^2 = dx (a dx + 2 b dy) + c dy^2
        q = (a_g * dx).addcmul_(b_g, dy, value=2.0).mul_(dx).addcmul_(c_g * dy, dy)
        gauss = q.mul_(-0.5).exp_()
        raw = opacity.index_select(0, g).mul_(gauss)
        alpha = raw.clamp(max=settings.alpha_max)
        log_t, _ = log_transmittance(alpha, pairs.seg_id, pairs.seg_first)
        trans = log_t.exp_()
        w = alpha * trans
        npix = pairs.stride * pairs.height
        nf = feats.shape[1]
        out = torch.zeros(nf + 1, npix, dtype=u.dtype, device=u.device)
        feat_cols = [feats[:, i].contiguous() for i in range(nf)]
        for i, col in enumerate(feat_cols):
            out[i].index_add_(0, pix, col.index_select(0, g).mul_(w))
        out[nf].index_add_(0, pix, w)
        ctx.save_for_backward(dx, dy, a_g, b_g, c_g, gauss, raw, alpha, trans, w, *feat_cols)
        ctx.pairs = pairs
        ctx.num_gaussians = u.shape[0]
        ctx.alpha_max = settings.alpha_max
        return out

    @staticmethod
    def backward(ctx: Any, grad_out: Tensor) -> tuple[Tensor | None, ...]:  # noqa: ANN401
        dx, dy, a_g, b_g, c_g, gauss, raw, alpha, trans, w, *feat_cols = ctx.saved_tensors
        pairs: PairList = ctx.pairs
        g, pix, n = pairs.gaussian, pairs.pixel, ctx.num_gaussians
        grad_out = grad_out.contiguous()

        def scatter(x: Tensor) -> Tensor:  # per pair -> per Gaussian sum
            return torch.zeros(n, dtype=x.dtype, device=x.device).scatter_add_(0, g, x)

        # g_k = sum_c dL/dout_c(pixel) * f_c(k), the silhouette's feature being 1.
        gk = grad_out[len(feat_cols)].index_select(0, pix)
        d_feats = []
        for i, col in enumerate(feat_cols):
            go = grad_out[i].index_select(0, pix)
            gk.addcmul_(go, col.index_select(0, g))
            d_feats.append(scatter(go.mul_(w)))
        # dL/dalpha_k = g_k T_k - R_k / (1 - alpha_k), R_k = sum_{j>k} g_j w_j within the pixel.
        suffix = _segment_suffix(gk * w, pairs.seg_id, pairs.seg_last)
        d_alpha = (gk.mul_(trans)).sub_(suffix.div_(1.0 - alpha))
        d_raw = torch.ops.aten.hardtanh_backward(d_alpha, raw, -1.0, ctx.alpha_max)  # clamp(max=alpha_max)
        d_opacity = scatter(d_raw * gauss)
        d_q = d_raw.mul_(raw).mul_(-0.5)  # raw = o exp(-q/2)
        # q = a dx^2 + 2 b dx dy + c dy^2 with dx = px - u, dy = py - v.
        d_u = scatter((a_g * dx).addcmul_(b_g, dy).mul_(d_q).mul_(-2.0))
        d_v = scatter((b_g * dx).addcmul_(c_g, dy).mul_(d_q).mul_(-2.0))
        d_qdx = d_q * dx
        d_a = scatter(d_qdx * dx)
        d_b = scatter(d_qdx.mul_(dy).mul_(2.0))
        d_c = scatter(d_q.mul_(dy).mul_(dy))
        return d_u, d_v, d_a, d_b, d_c, d_opacity, torch.stack(d_feats, dim=1), None, None


def composite(u: Tensor, v: Tensor, conic_a: Tensor, conic_b: Tensor, conic_c: Tensor,
              opacity: Tensor, feats: Tensor, pairs: PairList, settings: RenderSettings) -> Tensor:
    """Composite the pairs; returns (F + 1, H*W): the F feature images and the silhouette."""
    out: Tensor = _Composite.apply(u, v, conic_a, conic_b, conic_c, opacity, feats, pairs, settings)  # type: ignore[no-untyped-call]
    return out
