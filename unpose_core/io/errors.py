"""Errors of the I/O subpackage (images, bags, datasets)."""

from __future__ import annotations

from unpose_core.errors import UnposeError


class ImageError(UnposeError):
    """An image buffer cannot be decoded or encoded as asked (encoding, size, format)."""


class BagError(UnposeError):
    """A bag is missing, truncated, unreadable or lacks the requested topics."""


class DatasetError(UnposeError):
    """A dataset folder (BOP layout) is missing a file, a key, or an object."""
