"""Errors of the prior subpackage (multi-view diffusion prior and its uncertainty engine)."""

from __future__ import annotations

from unpose_core.errors import UnposeError


class PriorError(UnposeError):
    """Base class of the errors raised on purpose by :mod:`unpose_core.prior`."""


class UncertaintyError(PriorError):
    """The uncertainty engine cannot do what was asked.

    For instance: the named last layer is not a ``Conv2d`` or not the model's final operation, a
    fitting set is empty, or a saved posterior does not match the model it is loaded onto.
    """
