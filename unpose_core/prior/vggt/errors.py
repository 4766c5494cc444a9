"""Errors of the VGGT geometry source."""

from __future__ import annotations

from unpose_core.prior.errors import PriorError
from unpose_core.prior.wonder3d.errors import CheckpointError


class VggtError(PriorError):
    """VGGT cannot do what was asked (bad input, inconsistent config, degenerate alignment)."""


class VggtCheckpointError(CheckpointError):
    """A VGGT checkpoint is missing, unreadable, or its weights do not match the architecture.

    A :class:`~unpose_core.prior.wonder3d.errors.CheckpointError`, so that callers loading the Wonder3D
    prior with VGGT geometry handle both alike. The message names the path and the first missing,
    unexpected or mis-shaped parameter names.
    """
