"""Import open3d with libusb available.

open3d's wheels link libusb-1.0 (for Azure Kinect) and fail to import without it. Debian has it as
``libusb-1.0-0``; where it is absent we preload the copy shipped by the ``libusb-package`` wheel.
"""

from __future__ import annotations

import ctypes
import ctypes.util

if ctypes.util.find_library("usb-1.0") is None:
    import libusb_package

    ctypes.CDLL(str(libusb_package.get_library_path()), mode=ctypes.RTLD_GLOBAL)

import open3d as o3d  # noqa: E402

__all__ = ["o3d"]
