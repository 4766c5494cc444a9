"""VGGT (Visual Geometry Grounded Transformer, Wang et al., CVPR 2025) as a geometry source of the prior.

Our own PyTorch implementation of the released architecture (``facebook/VGGT-1B``), loadable from a
local checkpoint with strict key matching (:func:`load_vggt`; the tracking head is not built), and
:class:`VggtGeometry`, which places VGGT's depth of Wonder3D's generated views in their orthographic
view frames (:mod:`.geometry_source`).
"""

from __future__ import annotations

from unpose_core.prior.vggt.checkpoint import (
    SKIPPED_PREFIXES,
    check_state_dict,
    load_vggt,
    read_config,
    read_state_dict,
    save_vggt,
)
from unpose_core.prior.vggt.config import VggtConfig
from unpose_core.prior.vggt.errors import VggtCheckpointError, VggtError
from unpose_core.prior.vggt.geometry_source import (
    Similarity,
    VggtGeometry,
    VggtGeometryConfig,
    fit_orthographic_similarity,
)
from unpose_core.prior.vggt.model import VGGT, VggtOutput, decode_pose, unproject_depth

__all__ = [
    "SKIPPED_PREFIXES",
    "VGGT",
    "Similarity",
    "VggtCheckpointError",
    "VggtConfig",
    "VggtError",
    "VggtGeometry",
    "VggtGeometryConfig",
    "VggtOutput",
    "check_state_dict",
    "decode_pose",
    "fit_orthographic_similarity",
    "load_vggt",
    "read_config",
    "read_state_dict",
    "save_vggt",
    "unproject_depth",
]
