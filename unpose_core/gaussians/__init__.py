"""Object models as isotropic 3D Gaussian fields: field, differentiable renderer, mapping.

Public entry points:
- :class:`GaussianField` (``field``): parameters, RGB-D initialisation, save/load, arrays for messages.
- :func:`render` / :func:`render_gaussians` (``render``): colour, depth and silhouette at
  ``T_camera_object @ exp(xi)``, optionally over a crop (:class:`Roi`), differentiable.
- :class:`Mapper` / :class:`MappingConfig` / :class:`Keyframe` (``mapping``): incremental,
  certainty-weighted mapping.
- :func:`write_gaussian_ply`, :func:`write_point_cloud_ply` (``ply``): exports.
"""

from __future__ import annotations

from unpose_core.gaussians.backend import GaussianTensors, RenderBackend, RenderOutput, RenderSettings
from unpose_core.gaussians.camera import Roi, crop_intrinsics, mask_roi
from unpose_core.gaussians.densify import DensifyRule, PruneRule
from unpose_core.gaussians.errors import FieldFileError, GaussianError, MappingError, RenderError
from unpose_core.gaussians.field import GaussianArrays, GaussianField
from unpose_core.gaussians.keyframe import Keyframe, MappingStats
from unpose_core.gaussians.losses import LossConfig
from unpose_core.gaussians.mapping import Mapper, MappingConfig
from unpose_core.gaussians.pairs import PairList
from unpose_core.gaussians.ply import write_gaussian_ply, write_point_cloud_ply
from unpose_core.gaussians.render import TorchBackend, get_backend, render, render_gaussians
from unpose_core.gaussians.se3 import se3_exp

__all__ = [
    "DensifyRule",
    "FieldFileError",
    "GaussianArrays",
    "GaussianError",
    "GaussianField",
    "GaussianTensors",
    "Keyframe",
    "LossConfig",
    "Mapper",
    "MappingConfig",
    "MappingError",
    "MappingStats",
    "PairList",
    "PruneRule",
    "RenderBackend",
    "RenderError",
    "RenderOutput",
    "RenderSettings",
    "Roi",
    "TorchBackend",
    "crop_intrinsics",
    "get_backend",
    "mask_roi",
    "render",
    "render_gaussians",
    "se3_exp",
    "write_gaussian_ply",
    "write_point_cloud_ply",
]
