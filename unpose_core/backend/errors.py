"""Errors of the backend (matching, keyframes, retrieval, pose graph, relocalization)."""

from __future__ import annotations

from unpose_core.errors import UnposeError


class BackendError(UnposeError):
    """Bad input to the backend: empty mask, no depth on the object, unknown keyframe id, ..."""
