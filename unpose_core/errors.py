"""Base exception of the project; each subpackage derives its own from it."""

from __future__ import annotations


class UnposeError(Exception):
    """Base class of every error raised on purpose by unpose_core and unpose_ros."""
