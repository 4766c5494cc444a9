"""The object model: an isotropic 3D Gaussian field in the object's own frame (SplaTAM-style).

Parameters (leaf tensors, the optimiser's variables): centres ``means`` (N, 3) metres, ``log_radii``
(N, 1) log standard deviation in metres, ``colors`` (N, 3) raw RGB kept in [0, 1] by the optimiser
(clamped after each step, as SplaTAM stores them), ``opacity_logits`` (N, 1) with
``opacity = sigmoid(logit)``.
"""

from __future__ import annotations

import logging
import math
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from unpose_core.gaussians.backend import GaussianTensors
from unpose_core.gaussians.errors import FieldFileError

if TYPE_CHECKING:
    import numpy.typing as npt
    from torch import Tensor

    from unpose_core.interfaces import CameraIntrinsics, Float32Array, FloatArray, UInt8Array

log = logging.getLogger(__name__)

FILE_FORMAT_VERSION = 2
"""Version tag stored in field files (``.npz``); version 1 (no ``surface``) still loads."""
_PARAM_NAMES = ("means", "log_radii", "colors", "opacity_logits", "surface")
_PARAM_WIDTHS = {"means": 3, "log_radii": 1, "colors": 3, "opacity_logits": 1, "surface": 3}


@dataclass(frozen=True)
class GaussianArrays:
    """Activated field as float32 numpy arrays, the payload of the ROS ``GaussianField`` message."""

    means: Float32Array
    """(N, 3) centres in the object frame, metres."""
    radii: Float32Array
    """(N,) standard deviations, metres."""
    colors: Float32Array
    """(N, 3) RGB in [0, 1]."""
    opacities: Float32Array
    """(N,) in (0, 1)."""

    def __len__(self) -> int:
        """Return the number of Gaussians."""
        return int(self.means.shape[0])


def _logit(p: float) -> float:
    return math.log(p / (1.0 - p))


class GaussianField:
    """A mutable set of isotropic Gaussians of one object; structural edits bump ``version``."""

    def __init__(self, means: Tensor, log_radii: Tensor, colors: Tensor, opacity_logits: Tensor,
                 surface: Tensor | None = None) -> None:
        """Wrap parameter tensors of shapes (N, 3), (N, 1), (N, 3), (N, 1)[, (N, 3)] on one device and dtype.

        ``surface`` is each Gaussian's point on the object's surface, the geometry the field publishes
        (:meth:`to_arrays`); the renderer draws the Gaussians at ``means``. Mapping keeps the two apart
        (``MappingConfig.surface_points``) so that the colour fit, which spreads centres into a shell
        around the surface, does not move the geometry. None = a copy of ``means``.
        """
        n = means.shape[0]
        surface = means.detach().clone() if surface is None else surface
        for name, t in zip(_PARAM_NAMES, (means, log_radii, colors, opacity_logits, surface), strict=True):
            if t.shape != (n, _PARAM_WIDTHS[name]):
                msg = f"{name} must have shape ({n}, {_PARAM_WIDTHS[name]}), got {tuple(t.shape)}"
                raise FieldFileError(msg)
        self.means = means
        self.log_radii = log_radii
        self.colors = colors
        self.opacity_logits = opacity_logits
        self.surface = surface
        self.version = 0
        """Incremented whenever Gaussians are added or removed (invalidates pair lists, optimiser state)."""

    # --- construction -----------------------------------------------------------------------------
    @classmethod
    def empty(cls, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32) -> GaussianField:
        """Create a field without Gaussians."""
        z = torch.zeros((0, 3), device=device, dtype=dtype)
        z1 = torch.zeros((0, 1), device=device, dtype=dtype)
        return cls(z, z1, z.clone(), z1.clone())

    @classmethod
    def from_arrays(cls, arrays: GaussianArrays, device: torch.device | str = "cpu",
                    dtype: torch.dtype = torch.float32) -> GaussianField:
        """Rebuild a field from activated arrays (inverse of :meth:`to_arrays`)."""
        def t(a: npt.ArrayLike) -> Tensor:
            return torch.as_tensor(np.asarray(a, dtype=np.float64), device=device).to(dtype)

        opac = np.clip(np.asarray(arrays.opacities, dtype=np.float64), 1e-6, 1 - 1e-6)
        return cls(t(arrays.means).reshape(-1, 3), torch.log(t(arrays.radii)).reshape(-1, 1),
                   t(arrays.colors).reshape(-1, 3), t(np.log(opac / (1 - opac))).reshape(-1, 1))

    @classmethod
    def from_points(cls, points: FloatArray | Tensor, colors: npt.ArrayLike | Tensor, radii: npt.ArrayLike | Tensor,
                    opacity: float, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32,
                    ) -> GaussianField:
        """Gaussians at ``points`` (N, 3) with RGB ``colors`` (N, 3) in [0, 1] and ``radii`` (N,)."""
        def t(a: npt.ArrayLike | Tensor) -> Tensor:
            if isinstance(a, torch.Tensor):
                return a.detach().to(device=device, dtype=dtype)
            return torch.as_tensor(np.asarray(a, dtype=np.float64), device=device).to(dtype)

        means = t(points).reshape(-1, 3)
        n = means.shape[0]
        logits = torch.full((n, 1), _logit(opacity), device=device, dtype=dtype)
        return cls(means, torch.log(t(radii).reshape(-1, 1)), t(colors).reshape(-1, 3).clamp(0, 1), logits)

    @classmethod
    def from_rgbd(cls, color: UInt8Array, depth: Float32Array, mask: npt.NDArray[np.bool_] | None,
                  intrinsics: CameraIntrinsics, T_object_camera: FloatArray, *, budget: int | None = None,
                  opacity: float = 0.9, radius_scale: float = 1.0, seed: int = 0,
                  device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32) -> GaussianField:
        """SplaTAM initialisation: one Gaussian per valid masked pixel, radius = depth / focal.

        Args:
            color: (H, W, 3) uint8 RGB.
            depth: (H, W) float32 metres, 0 = no measurement.
            mask: (H, W) bool pixels to use (None = every pixel with depth).
            intrinsics: Camera of the images.
            T_object_camera: (4, 4) pose of the camera in the object frame.
            budget: At most this many Gaussians; a seeded random subset of the pixels is used and
                radii grow by ``sqrt(pixels / budget)`` so that the surface stays covered.
            opacity: Initial opacity of every Gaussian.
            radius_scale: Radii are this times one pixel's footprint (SplaTAM: 1).
            seed: Seed of the subsampling.
            device: Torch device of the field.
            dtype: Torch dtype of the field.

        Returns:
            The new field (empty when no pixel is valid).

        """
        points_c, rgb, radii = rgbd_to_gaussians(color, depth, mask, intrinsics, budget=budget, seed=seed)
        T = np.asarray(T_object_camera, dtype=np.float64)
        points_o = points_c @ T[:3, :3].T + T[:3, 3]
        return cls.from_points(points_o, rgb, radii * radius_scale, opacity, device=device, dtype=dtype)

    # --- properties ---------------------------------------------------------------------------------
    @property
    def num(self) -> int:
        """Number of Gaussians N."""
        return int(self.means.shape[0])

    @property
    def device(self) -> torch.device:
        """Device of every parameter."""
        return self.means.device

    @property
    def dtype(self) -> torch.dtype:
        """Floating dtype of every parameter."""
        return self.means.dtype

    def parameters(self) -> dict[str, Tensor]:
        """Return the five parameter tensors by name (the same objects, not copies)."""
        return {name: getattr(self, name) for name in _PARAM_NAMES}

    def set_parameters(self, params: dict[str, Tensor]) -> None:
        """Replace all parameters at once (same N for all); bumps ``version`` if N changed."""
        old = self.num
        for name in _PARAM_NAMES:
            setattr(self, name, params[name])
        if self.num != old:
            self.version += 1

    def activated(self) -> GaussianTensors:
        """Centres, radii, colours and opacities as the renderer takes them (differentiable)."""
        return GaussianTensors(means=self.means, radii=torch.exp(self.log_radii[:, 0]), colors=self.colors,
                               opacities=torch.sigmoid(self.opacity_logits[:, 0]))

    # --- edits --------------------------------------------------------------------------------------
    def append(self, other: GaussianField) -> None:
        """Add ``other``'s Gaussians (converted to this field's device and dtype)."""
        if other.num == 0:
            return
        params = {name: torch.cat([getattr(self, name).detach(),
                                   getattr(other, name).detach().to(self.device, self.dtype)])
                  for name in _PARAM_NAMES}
        self.set_parameters(params)

    def keep(self, mask: Tensor) -> None:
        """Keep only the Gaussians where ``mask`` (N,) bool is true."""
        if bool(mask.all()):
            return
        self.set_parameters({name: getattr(self, name).detach()[mask] for name in _PARAM_NAMES})

    def finite_mask(self) -> Tensor:
        """(N,) bool: Gaussians whose every parameter is finite (a NaN mean makes the whole model unusable)."""
        with torch.no_grad():
            ok = torch.ones(self.num, dtype=torch.bool, device=self.device)
            for name in _PARAM_NAMES:
                ok &= torch.isfinite(getattr(self, name)).all(dim=1)
        return ok

    def finite_count(self) -> int:
        """Number of Gaussians whose every parameter is finite."""
        return int(self.finite_mask().sum())

    def sanitize(self) -> int:
        """Drop the Gaussians with a non-finite parameter; returns how many were dropped."""
        ok = self.finite_mask()
        dropped = self.num - int(ok.sum())
        if dropped:
            self.keep(ok)
        return dropped

    def clone(self) -> GaussianField:
        """Detached copy."""
        return self.to(self.device, self.dtype)

    def to(self, device: torch.device | str, dtype: torch.dtype | None = None) -> GaussianField:
        """Detached copy on ``device`` (and ``dtype``)."""
        dtype = dtype or self.dtype
        return GaussianField(*(getattr(self, n).detach().to(device=device, dtype=dtype).clone() for n in _PARAM_NAMES))

    # --- export -------------------------------------------------------------------------------------
    def to_arrays(self) -> GaussianArrays:
        """Activated float32 numpy arrays (for the ROS message, viewers, grasp planners).

        Their ``means`` are the surface points (the geometry; equal to the rendering centres unless
        mapping keeps them apart).
        """
        with torch.no_grad():
            g = self.activated()
            return GaussianArrays(
                means=self.surface.detach().cpu().numpy().astype(np.float32),
                radii=g.radii.cpu().numpy().astype(np.float32),
                colors=g.colors.clamp(0, 1).cpu().numpy().astype(np.float32),
                opacities=g.opacities.cpu().numpy().astype(np.float32))

    def point_cloud(self, min_opacity: float = 0.5) -> tuple[FloatArray, UInt8Array]:
        """Centres (M, 3) float64 and RGB (M, 3) uint8 of the Gaussians at least ``min_opacity`` opaque."""
        a = self.to_arrays()
        sel = a.opacities >= min_opacity
        return a.means[sel].astype(np.float64), np.round(a.colors[sel] * 255.0).astype(np.uint8)

    def save(self, path: Path | str) -> None:
        """Write the parameters to ``path`` (``.npz``, float32, atomic rename)."""
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        arrays = {n: getattr(self, n).detach().cpu().to(torch.float32).numpy() for n in _PARAM_NAMES}
        try:
            with tmp.open("wb") as f:
                np.savez(f, format_version=np.int64(FILE_FORMAT_VERSION), **arrays)
            tmp.replace(path)
        except BaseException:  # a full disk or a kill: leave the old file, not a half-written temp
            tmp.unlink(missing_ok=True)
            raise
        log.debug("saved %d Gaussians to %s", self.num, path)

    @classmethod
    def load(cls, path: Path | str, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32,
             ) -> GaussianField:
        """Read a field written by :meth:`save`."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                version = int(data["format_version"])
                if version not in (1, FILE_FORMAT_VERSION):
                    msg = f"{path}: unsupported field file version {version}"
                    raise FieldFileError(msg)
                names = _PARAM_NAMES if version == FILE_FORMAT_VERSION else _PARAM_NAMES[:4]
                tensors = [torch.as_tensor(data[n], device=device).to(dtype) for n in names]
        except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile) as err:
            msg = f"cannot read Gaussian field file {path}: {err}"
            raise FieldFileError(msg) from None
        return cls(*tensors)

    def __repr__(self) -> str:
        """Short description."""
        return f"GaussianField(num={self.num}, device={self.device}, dtype={self.dtype})"


def rgbd_to_gaussians(color: UInt8Array, depth: Float32Array, mask: npt.NDArray[np.bool_] | None,
                      intrinsics: CameraIntrinsics, *, budget: int | None = None, seed: int = 0,
                      orthographic: bool = False) -> tuple[FloatArray, Float32Array, Float32Array]:
    """Camera-frame centres (M, 3), RGB (M, 3) in [0, 1] and radii (M,) of the valid masked pixels.

    Radius = one pixel's footprint (depth / mean focal length; 1 / focal for orthographic views, whose
    focal lengths are pixels per metre), times ``sqrt(pixels / M)`` when the pixels are subsampled to
    ``budget`` so that the surface stays covered.
    """
    valid = depth > 0
    if mask is not None:
        valid &= mask.astype(bool)
    v, u = np.nonzero(valid)
    n_valid = len(v)
    if budget is not None and n_valid > budget:
        pick = np.sort(np.random.default_rng(seed).choice(n_valid, size=budget, replace=False))
        v, u = v[pick], u[pick]
    z = depth[v, u].astype(np.float64)
    scale = np.ones_like(z) if orthographic else z  # metres per unit of normalised image coordinate
    points = np.stack([(u - intrinsics.cx) * scale / intrinsics.fx, (v - intrinsics.cy) * scale / intrinsics.fy, z],
                      axis=1)
    focal = 0.5 * (intrinsics.fx + intrinsics.fy)
    grow = math.sqrt(n_valid / len(v)) if len(v) else 1.0
    radii = (scale / focal * grow).astype(np.float32)
    rgb = (color[v, u].astype(np.float32) / 255.0).reshape(-1, 3)
    return points, rgb, radii
