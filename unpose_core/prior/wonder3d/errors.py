"""Errors of the Wonder3D backend of the multi-view prior."""

from __future__ import annotations

from unpose_core.prior.errors import PriorError


class Wonder3DError(PriorError):
    """The Wonder3D backend cannot do what was asked (bad input, missing posterior, unsupported option)."""


class CheckpointError(Wonder3DError):
    """A Wonder3D checkpoint folder is missing a file, or its weights do not match the architecture.

    The message names the component (``unet``, ``vae``, ``image_encoder``, ...) and the offending
    parameter names: missing keys, unexpected keys and shape mismatches.
    """
