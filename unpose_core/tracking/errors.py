"""Errors of the tracking stage."""

from __future__ import annotations

from unpose_core.errors import UnposeError


class TrackingError(UnposeError):
    """A frame or model the tracker cannot use (the message says why)."""
