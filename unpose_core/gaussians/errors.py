"""Errors of the Gaussian-field subpackage (field files, rendering, mapping)."""

from __future__ import annotations

from unpose_core.errors import UnposeError


class GaussianError(UnposeError):
    """Base class of the errors raised on purpose by :mod:`unpose_core.gaussians`."""


class FieldFileError(GaussianError):
    """A field file is missing, truncated, of an unknown version or holds inconsistent arrays."""


class RenderError(GaussianError):
    """A render request is invalid (bad pose shape, empty crop, unknown backend)."""


class MappingError(GaussianError):
    """A keyframe or mapping request is invalid (shape mismatch, unknown keyframe id)."""
