"""Adam for a Gaussian field whose size changes (densification appends rows, pruning removes rows).

``torch.optim.Adam`` keys its state by tensor identity, which breaks whenever the field's tensors are
re-created by ``cat``/indexing. This small Adam keeps its moments next to the parameters by name and
edits them with the same row operations as the field.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from collections.abc import Mapping

    from torch import Tensor

    from unpose_core.gaussians.field import GaussianField


@dataclass
class _Moments:
    m: Tensor
    v: Tensor


class FieldAdam:
    """Adam (Kingma & Ba) over the named parameters of a :class:`GaussianField`, one learning rate each."""

    def __init__(self, field: GaussianField, lrs: Mapping[str, float], betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-15) -> None:
        """Create zero moments for every parameter with a learning rate > 0 in ``lrs``.

        Args:
            field: The field to optimise; its tensors are updated in place.
            lrs: Learning rate per parameter name (``means``, ``log_radii``, ``colors``, ``opacity_logits``);
                names with rate 0 or missing are frozen.
            betas: Adam's moment decay rates.
            eps: Adam's denominator epsilon (3DGS/SplaTAM use 1e-15).

        """
        self.field = field
        self.lrs = {k: float(v) for k, v in lrs.items() if v > 0}
        self.betas = betas
        self.eps = eps
        self.step_count = 0
        self._state: dict[str, _Moments] = {}
        self._synced_num = -1
        self.sync()

    def sync(self) -> None:
        """(Re)create moments of the right size if the field was edited behind the optimiser's back."""
        params = self.field.parameters()
        for name in self.lrs:
            p = params[name]
            st = self._state.get(name)
            if st is None or st.m.shape != p.shape:
                self._state[name] = _Moments(torch.zeros_like(p), torch.zeros_like(p))
        self._synced_num = self.field.num

    def append_rows(self, n: int) -> None:
        """Zero moments for ``n`` Gaussians just appended to the field."""
        for st in self._state.values():
            pad = torch.zeros((n, st.m.shape[1]), dtype=st.m.dtype, device=st.m.device)
            st.m = torch.cat([st.m, pad])
            st.v = torch.cat([st.v, pad.clone()])
        self._synced_num = self.field.num

    def keep_rows(self, mask: Tensor) -> None:
        """Keep the moments of the Gaussians kept by ``field.keep(mask)``."""
        for st in self._state.values():
            st.m, st.v = st.m[mask], st.v[mask]
        self._synced_num = self.field.num

    def requires_grad(self) -> None:
        """Mark the optimised parameters as leaves requiring grad (after edits re-created them)."""
        for name in self.lrs:
            getattr(self.field, name).requires_grad_(requires_grad=True)

    @torch.no_grad()
    def step(self, lr_scale: float = 1.0) -> None:
        """One Adam update from the ``.grad`` of the field's parameters, then clear the gradients.

        ``lr_scale`` multiplies every learning rate for this step (annealing).
        """
        if self._synced_num != self.field.num:
            self.sync()
        self.step_count += 1
        b1, b2 = self.betas
        bc1, bc2 = 1.0 - b1 ** self.step_count, 1.0 - b2 ** self.step_count
        for name, lr in self.lrs.items():
            p = getattr(self.field, name)
            if p.grad is None:
                continue
            st = self._state[name]
            g = p.grad
            st.m.mul_(b1).add_(g, alpha=1.0 - b1)
            st.v.mul_(b2).addcmul_(g, g, value=1.0 - b2)
            denom = (st.v / bc2).sqrt_().add_(self.eps)
            p.addcdiv_(st.m, denom, value=-lr * lr_scale / bc1)
            p.grad = None
