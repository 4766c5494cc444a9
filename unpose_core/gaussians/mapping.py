"""Incremental, uncertainty-weighted mapping of one object's Gaussian field from keyframes.

Usage: ``mapper = MappingConfig().setup()``, then per keyframe ``kf_id = mapper.add_keyframe(kf)``
(the first one initialises the field, later ones densify it) and ``mapper.optimize(iterations, window)``;
the backend's refined poses come back through ``mapper.update_keyframe_poses``. Real and virtual
(prior) keyframes are treated alike; virtual ones carry the prior's per-pixel certainty.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import torch

from unpose_core.gaussians.adam import FieldAdam
from unpose_core.gaussians.backend import RenderSettings
from unpose_core.gaussians.camera import Roi, crop_intrinsics, mask_roi
from unpose_core.gaussians.consistency import seen_through
from unpose_core.gaussians.densify import DensifyRule, PruneRule, densify_mask, prune_keep_mask
from unpose_core.gaussians.errors import MappingError
from unpose_core.gaussians.field import GaussianField, rgbd_to_gaussians
from unpose_core.gaussians.keyframe import Keyframe, MappingStats
from unpose_core.gaussians.losses import LossConfig, LossTerms, mapping_loss, surface_loss
from unpose_core.gaussians.render import BackendName, get_backend, render
from unpose_core.gaussians.sensor import DepthSensorModel

if TYPE_CHECKING:
    from collections.abc import Callable, Mapping

    import numpy.typing as npt
    from torch import Tensor

    from unpose_core.gaussians.backend import RenderOutput
    from unpose_core.gaussians.pairs import PairList
    from unpose_core.interfaces import CameraIntrinsics, Float32Array, FloatArray

log = logging.getLogger(__name__)



@dataclass(frozen=True)
class MappingConfig:
    """Mapping hyper-parameters (SplaTAM's defaults adapted to table-top objects)."""

    _target: type[Mapper] = field(default_factory=lambda: Mapper)
    """Class built by :meth:`setup`."""
    device: str = "cpu"
    """Torch device of a new field (an existing field keeps its own)."""
    seed: int = 0
    """Seed of subsampling and keyframe order."""
    init_budget: int = 20_000
    """At most this many Gaussians from the first keyframe (seeded subsample of its masked pixels)."""
    densify_budget: int = 5_000
    """At most this many Gaussians added per densification of one keyframe."""
    max_gaussians: int = 200_000
    """Hard cap of the field's size."""
    init_opacity: float = 0.9
    """Opacity of new Gaussians."""
    init_radius_scale: float = 0.7
    """New radii are this times one pixel's footprint (SplaTAM: 1; smaller is sharper, larger covers
    better)."""
    lr_means: float = 1e-4
    """Adam step of the centres, metres."""
    lr_log_radii: float = 1e-2
    """Adam step of the log radii."""
    lr_colors: float = 5e-3
    """Adam step of the RGB values."""
    lr_opacity_logits: float = 5e-2
    """Adam step of the opacity logits."""
    loss: LossConfig = field(default_factory=LossConfig)
    """Loss weights and the silhouette gate."""
    densify: DensifyRule = field(default_factory=DensifyRule)
    """Where a new keyframe adds Gaussians."""
    prune: PruneRule = field(default_factory=PruneRule)
    """Which Gaussians are removed."""
    prune_every: int = 20
    """Prune every this many iterations (and at the end of :meth:`Mapper.optimize`); 0 = never."""
    crop_pad_px: int = 16
    """Keyframes are cropped to their mask's bounding box grown by this many pixels."""
    reuse_pairs: int = 5
    """Iterations a keyframe's (pixel, Gaussian) list is reused before it is rebuilt (1 = always rebuild)."""
    surface_points: bool = True
    """Keep each Gaussian's surface point (the published geometry, ``GaussianField.surface``) apart
    from its rendering centre: only the depth-map surface term moves it, so it averages the views'
    measured depth while the colour fit moves the centres as it needs (see ``unpose bench-field``)."""
    depth_noise: DepthSensorModel = field(default_factory=DepthSensorModel)
    """Depth noise of the real keyframes' camera: their depth weighs ``sigma(ref) / sigma(z)`` in the surface term
    (:mod:`unpose_core.gaussians.sensor`; presets in ``SENSOR_PRESETS``)."""
    render: RenderSettings = field(default_factory=RenderSettings)
    """Rasterization constants (tracking must render with the same ones)."""
    backend: BackendName = "torch"
    """Rasterizer: ``torch`` (any device), ``gsplat`` (CUDA; adapter not yet validated) or ``auto`` (gsplat
    on CUDA when installed, else torch)."""

    def setup(self, gaussian_field: GaussianField | None = None) -> Mapper:
        """Build the mapper, optionally around an existing (e.g. restored) field."""
        return self._target(self, gaussian_field)



@dataclass
class _PreparedKeyframe:
    """A keyframe cut to its crop, as tensors on the field's device, with its render cache."""

    source: Keyframe
    roi: Roi
    intrinsics: CameraIntrinsics
    color: Tensor
    depth: Tensor
    mask: Tensor
    certainty: Tensor
    depth_weight: Tensor
    """Sensor-noise weight of each pixel's depth (1 for virtual views)."""
    T_camera_object: Tensor
    depth_ref: float
    pairs: PairList | None = None
    pairs_age: int = 0
    pairs_version: int = -1


class Mapper:
    """Owns one object's field, its keyframes and the optimiser state."""

    def __init__(self, config: MappingConfig, gaussian_field: GaussianField | None = None) -> None:
        """Start from ``gaussian_field`` (kept, not copied) or an empty field on ``config.device``."""
        self.config = config
        self.field = gaussian_field if gaussian_field is not None else GaussianField.empty(config.device)
        self._keyframes: dict[int, _PreparedKeyframe] = {}
        self._next_id = 0
        self._rng = np.random.default_rng(config.seed)
        self._adam = FieldAdam(self.field, {"means": config.lr_means, "log_radii": config.lr_log_radii,
                                            "colors": config.lr_colors, "opacity_logits": config.lr_opacity_logits,
                                            "surface": config.lr_means if config.surface_points else 0.0})
        self._iterations = 0
        self._backend = get_backend(config.backend, self.field.device)

    # --- keyframes ----------------------------------------------------------------------------------
    @property
    def keyframe_ids(self) -> list[int]:
        """Ids of the keyframes, oldest first."""
        return list(self._keyframes)

    def keyframe(self, keyframe_id: int) -> Keyframe:
        """Return the keyframe as it was added (with its latest pose)."""
        return self._get(keyframe_id).source

    def add_keyframe(self, keyframe: Keyframe, *, densify: bool = True) -> int:
        """Store a keyframe; initialise the field from it if empty, else densify from it. Returns its id.

        ``densify=False`` only stores it (re-attaching the keyframes of a field restored from disk).
        """
        prepared = self._prepare(keyframe)
        kf_id = self._next_id
        self._next_id += 1
        self._keyframes[kf_id] = prepared
        if self.field.num == 0:
            self._add_gaussians(keyframe, _usable(keyframe) & (keyframe.depth > 0), self.config.init_budget)
        elif densify:
            self.densify(kf_id)
        log.info("keyframe %d (%s) added, field has %d Gaussians", kf_id,
                 "virtual" if keyframe.is_virtual else "real", self.field.num)
        return kf_id

    def remove_keyframe(self, keyframe_id: int) -> None:
        """Forget a keyframe (its Gaussians stay)."""
        self._get(keyframe_id)
        del self._keyframes[keyframe_id]

    def update_keyframe_poses(self, poses: Mapping[int, FloatArray]) -> None:
        """Replace keyframe poses ``{id: T_object_camera}`` (from the pose graph)."""
        for kf_id, T in poses.items():
            kf = self._get(kf_id)
            T64 = np.asarray(T, dtype=np.float64)
            if T64.shape != (4, 4):
                msg = f"pose of keyframe {kf_id} must be 4x4, got {T64.shape}"
                raise MappingError(msg)
            kf.source = dataclasses.replace(kf.source, T_object_camera=T64)
            kf.T_camera_object = self._pose_tensor(T64)
            kf.pairs = None

    # --- mapping ------------------------------------------------------------------------------------
    def densify(self, keyframe_id: int) -> int:
        """Add Gaussians at the pixels of a keyframe the field does not explain; returns how many."""
        kf = self._get(keyframe_id)
        with torch.no_grad():
            out = self._render(kf, reuse=False)
            sel = densify_mask(out.silhouette, out.normalized_depth(), kf.depth, kf.mask & (kf.certainty > 0),
                               self.config.densify)
        full = np.zeros(kf.source.mask.shape, dtype=bool)
        full[kf.roi.slices] = sel.cpu().numpy()
        return self._add_gaussians(kf.source, full, self.config.densify_budget)

    def optimize(self, iterations: int, window: int | None = None, *, final_lr_scale: float = 1.0,
                 should_stop: Callable[[], bool] | None = None) -> MappingStats:
        """Run ``iterations`` Adam steps, one keyframe per step, cycling over the newest ``window`` keyframes.

        Args:
            iterations: Number of optimisation steps (each renders one keyframe crop).
            window: Use only the newest ``window`` keyframes; None = all.
            final_lr_scale: The learning rates decay exponentially over the call from 1 to this factor.
                A final pass over all keyframes with 0.1 gains about 1 dB of held-out PSNR at the
                same number of steps (3DGS anneals likewise): full steps keep fitting one keyframe at
                the expense of the others, small ones settle on what all of them agree on.
            should_stop: Checked before every step; when it returns True the call ends there (a node
                shutting down). The field stays consistent: every step is whole, and the end-of-call
                prune still runs.

        Returns:
            Loss and size summary.

        """
        t0 = time.perf_counter()
        ids = self.keyframe_ids if window is None else self.keyframe_ids[-window:]
        if not ids or self.field.num == 0 or iterations <= 0:
            return MappingStats(0, float("nan"), float("nan"), float("nan"), self.field.num, 0, 0.0)
        order: list[int] = []
        losses: list[float] = []
        recent: dict[int, LossTerms] = {}
        pruned = 0
        stopped = False
        for step in range(iterations):
            if should_stop is not None and should_stop():
                stopped = True
                break
            if not order:
                order = [ids[i] for i in self._rng.permutation(len(ids))]
            kf_id = order.pop()
            terms = self._step(self._keyframes[kf_id], final_lr_scale ** (step / max(iterations - 1, 1)))
            recent[kf_id] = terms
            losses.append(terms.total)
            self._iterations += 1
            if self.config.prune_every and self._iterations % self.config.prune_every == 0:
                pruned += self.prune()
        pruned += self.prune() if self.config.prune_every and losses else 0
        if not losses:  # stopped before the first step
            return MappingStats(0, float("nan"), float("nan"), float("nan"), self.field.num, pruned,
                                time.perf_counter() - t0, stopped=True)
        # Losses differ between keyframes: compare the first and the last pass over the window.
        first, last = float(np.mean(losses[: len(ids)])), float(np.mean(losses[-len(ids):]))
        depth_l1 = float(np.mean([t.depth for t in recent.values()]))
        stats = MappingStats(len(losses), first, last, depth_l1, self.field.num, pruned, time.perf_counter() - t0,
                             stopped=stopped)
        log.debug("mapping: %s", stats)
        return stats

    def prune(self) -> int:
        """Remove transparent and oversized Gaussians; returns how many were removed."""
        keep = prune_keep_mask(self.field, self.config.prune)
        removed = int((~keep).sum())
        if removed:
            self.field.keep(keep)
            self._adam.keep_rows(keep)
        return removed

    def carve(self, keyframe_id: int, tolerance_m: float = 0.005, radius_sigmas: float = 3.0) -> int:
        """Remove Gaussians a real keyframe sees through: in front of its measured depth along the ray.

        A real frame's depth is certain where the prior's guess is not: a prior surface hanging in
        front of an observed surface (or in front of the background) is wrong, and the mapping loss
        alone only fades it where it is silhouetted. Returns how many were removed.
        """
        kf = self._get(keyframe_id).source
        if kf.is_virtual or kf.orthographic or self.field.num == 0:
            return 0
        means, radii = self.centres()
        return self.remove_gaussians(seen_through(means, radii, kf, tolerance_m, radius_sigmas))

    def real_keyframes(self) -> list[Keyframe]:
        """The real (camera) keyframes, oldest first."""
        return [k.source for k in self._keyframes.values() if not k.source.is_virtual and not k.source.orthographic]

    def virtual_keyframe_ids(self) -> list[int]:
        """Ids of the prior's (virtual) keyframes."""
        return [i for i, k in self._keyframes.items() if k.source.is_virtual]

    def set_weight(self, keyframe_id: int, weight: Float32Array) -> None:
        """Replace the per-pixel weight the loss uses for a keyframe ((H, W), the keyframe's own stays its source)."""
        kf = self._get(keyframe_id)
        if weight.shape != kf.source.depth.shape:
            msg = f"weight of keyframe {keyframe_id} must be {kf.source.depth.shape}, got {weight.shape}"
            raise MappingError(msg)
        rows, cols = kf.roi.slices
        crop = np.ascontiguousarray(weight[rows, cols], dtype=np.float32)
        kf.certainty = torch.as_tensor(crop, device=self.field.device).to(self.field.dtype)

    def centres(self) -> tuple[FloatArray, FloatArray]:
        """(N, 3) centres and (N,) radii of the field, float64 numpy."""
        with torch.no_grad():
            g = self.field.activated()
            return (g.means.detach().cpu().numpy().astype(np.float64),
                    g.radii.detach().cpu().numpy().astype(np.float64).reshape(-1))

    def remove_gaussians(self, drop: npt.NDArray[np.bool_]) -> int:
        """Remove the Gaussians where ``drop`` (N,) is true (with their optimiser state); returns how many."""
        removed = int(drop.sum())
        if removed:
            keep = torch.as_tensor(~drop, device=self.field.device)
            self.field.keep(keep)
            self._adam.keep_rows(keep)
            for prepared in self._keyframes.values():
                prepared.pairs = None
        return removed

    def render_keyframe(self, keyframe_id: int) -> RenderOutput:
        """Render the field over a keyframe's crop (no gradients), for inspection."""
        with torch.no_grad():
            return self._render(self._get(keyframe_id), reuse=False)

    # --- internals ----------------------------------------------------------------------------------
    def _get(self, keyframe_id: int) -> _PreparedKeyframe:
        try:
            return self._keyframes[keyframe_id]
        except KeyError:
            msg = f"unknown keyframe id {keyframe_id}"
            raise MappingError(msg) from None

    def _pose_tensor(self, T_object_camera: FloatArray) -> Tensor:
        T_camera_object = np.linalg.inv(np.asarray(T_object_camera, dtype=np.float64))
        return torch.as_tensor(T_camera_object, device=self.field.device).to(self.field.dtype)

    def _prepare(self, kf: Keyframe) -> _PreparedKeyframe:
        h, w = kf.depth.shape
        if kf.color.shape != (h, w, 3) or kf.mask.shape != (h, w) or (
                kf.certainty is not None and kf.certainty.shape != (h, w)):
            msg = "keyframe colour, depth, mask and certainty must share one (H, W)"
            raise MappingError(msg)
        if (kf.intrinsics.width, kf.intrinsics.height) != (w, h):
            msg = f"intrinsics are {kf.intrinsics.width}x{kf.intrinsics.height}, images {w}x{h}"
            raise MappingError(msg)
        roi = mask_roi(kf.mask.astype(bool), self.config.crop_pad_px, multiple=8) or Roi(0, 0, w, h)
        rows, cols = roi.slices
        dev, dt = self.field.device, self.field.dtype

        def t(a: npt.NDArray[np.generic]) -> Tensor:
            return torch.as_tensor(np.ascontiguousarray(a[rows, cols]), device=dev)

        cert = np.ones((h, w), np.float32) if kf.certainty is None else kf.certainty.astype(np.float32)
        real = not kf.is_virtual and not kf.orthographic
        depth_weight = self.config.depth_noise.depth_weight(kf.depth) if real else np.ones((h, w), np.float32)
        return _PreparedKeyframe(
            source=kf, roi=roi, intrinsics=crop_intrinsics(kf.intrinsics, roi),
            color=t(kf.color).to(dt) / 255.0, depth=t(kf.depth.astype(np.float32)).to(dt),
            mask=t(kf.mask.astype(bool)), certainty=t(cert).to(dt), depth_weight=t(depth_weight).to(dt),
            T_camera_object=self._pose_tensor(kf.T_object_camera), depth_ref=_median_depth(kf))

    def _render(self, kf: _PreparedKeyframe, *, reuse: bool) -> RenderOutput:
        pairs = None
        if reuse and kf.pairs is not None and kf.pairs_version == self.field.version \
                and kf.pairs_age < self.config.reuse_pairs:
            pairs = kf.pairs
            kf.pairs_age += 1
        spread = self.config.loss.depth_spread_weight > 0
        out = render(self.field, kf.intrinsics, kf.T_camera_object, settings=self.config.render, reuse=pairs,
                     backend=self._backend,
                     orthographic=kf.source.orthographic, depth_sq_ref=kf.depth_ref if spread else None)
        if pairs is None:
            kf.pairs, kf.pairs_age, kf.pairs_version = out.pairs, 1, self.field.version
        return out

    def _step(self, kf: _PreparedKeyframe, lr_scale: float = 1.0) -> LossTerms:
        self._adam.requires_grad()
        out = self._render(kf, reuse=True)
        # The sensor's depth weights go to the surface term only: the geometry averages the views by
        # their noise, the rendering fit stays as tuned (on views beyond 0.5 m they cost 0.1 dB).
        loss, terms = mapping_loss(out, kf.color, kf.depth, kf.mask, kf.certainty, self.config.loss, kf.depth_ref)
        surface = None
        if self.config.loss.surface_weight > 0:
            surface = self.config.loss.surface_weight * self._surface_term(kf, self.field.means)
        if self.config.surface_points:  # the geometry follows the measured depth alone (Adam: weight moot)
            surface = self._surface_term(kf, self.field.surface) + (0.0 if surface is None else surface)
        torch.autograd.backward(loss if surface is None else loss + surface)
        self._adam.step(lr_scale)
        with torch.no_grad():
            self.field.colors.clamp_(0.0, 1.0)
            if not self.config.surface_points:
                self.field.surface.copy_(self.field.means)
        return terms

    def _surface_term(self, kf: _PreparedKeyframe, points: Tensor) -> Tensor:
        weight = kf.certainty * kf.depth_weight
        return surface_loss(points, kf.T_camera_object, kf.intrinsics, kf.depth, kf.mask, weight,
                            self.config.loss.surface_band_m, orthographic=kf.source.orthographic)

    def _add_gaussians(self, kf: Keyframe, pixels: npt.NDArray[np.bool_], budget: int) -> int:
        room = self.config.max_gaussians - self.field.num
        budget = min(budget, room)
        if budget <= 0 or not pixels.any():
            return 0
        seed = int(self._rng.integers(2**31))
        points_c, rgb, radii = rgbd_to_gaussians(kf.color, kf.depth, pixels, kf.intrinsics, budget=budget, seed=seed,
                                                 orthographic=kf.orthographic)
        T = np.asarray(kf.T_object_camera, dtype=np.float64)
        radii = radii * self.config.init_radius_scale
        new = GaussianField.from_points(points_c @ T[:3, :3].T + T[:3, 3], rgb, radii, self.config.init_opacity,
                                        device=self.field.device, dtype=self.field.dtype)
        self.field.append(new)
        self._adam.append_rows(new.num)
        for kf_state in self._keyframes.values():
            kf_state.pairs = None
        return new.num


def _usable(kf: Keyframe) -> npt.NDArray[np.bool_]:
    """Mask pixels with a non-zero certainty: the only ones that may create Gaussians."""
    usable = kf.mask.astype(bool)
    return usable if kf.certainty is None else usable & (kf.certainty > 0)


def _median_depth(kf: Keyframe) -> float:
    """Median depth of the usable object pixels (the reference of the depth-spread moments)."""
    depths = kf.depth[_usable(kf) & (kf.depth > 0)]
    return float(np.median(depths)) if depths.size else 0.0
