"""Mapping stage: one object's Gaussian field from its keyframes, with carving and trust weights.

1. Start: the first real view (id 0) and the prior's views (ids 1..k), ``init_iterations`` steps;
   with ``first_model_iterations`` only that many, and :meth:`MappingStage.settle` runs the rest later
   (the node graph publishes the rough model in between).
2. Integrate: keyframes the backend accepted are added at the backend's (pose-graph) poses, the
   poses of the real keyframes already in the field are updated, ``keyframe_iterations`` steps.
3. Around every optimisation, multi-view consistency (:mod:`unpose_core.gaussians.consistency`):
   free-space carving by every real keyframe (real depth overrules the prior's guesses in front of
   it), Gaussians hidden just behind the measured surface in every real view removed, and the prior
   views' pixels whose surface a real view measured no longer weighed.
4. Trust: a Gaussian is measured (trust 1) when some real keyframe saw its surface within
   ``measured_tolerance_m``, else it has the prior's weight ``prior_point_weight``; tracking and
   verification lean on measured surface.
Keyframe ids are the graph's (:mod:`unpose_core.pipeline.records`); the mapper's own ids stay inside.
"""

from __future__ import annotations

import logging
import time
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from unpose_core.gaussians.consistency import consistency_pass, supersede_prior
from unpose_core.geometry.pointcloud import pixels_in_view
from unpose_core.pipeline.prior_stage import PipelineError
from unpose_core.pipeline.records import FIRST_KEYFRAME_ID, InitialKeyframes, ModelRecord, is_real_keyframe

if TYPE_CHECKING:
    from collections.abc import Callable, Mapping

    from unpose_core.gaussians.field import GaussianField
    from unpose_core.gaussians.keyframe import Keyframe, MappingStats
    from unpose_core.gaussians.mapping import Mapper
    from unpose_core.interfaces import Float32Array, FloatArray
    from unpose_core.pipeline.config import SessionConfig
    from unpose_core.pipeline.records import KeyframePosesRecord

log = logging.getLogger(__name__)


class MappingStage:
    """The field of one object and the keyframes in it."""

    def __init__(self, cfg: SessionConfig, object_id: int, mapper: Mapper | None = None, *, version: int = 0,
                 keyframe_ids: tuple[int, ...] = ()) -> None:
        """Empty (call :meth:`start`) or around an existing mapper (a model restored from disk)."""
        self.cfg = cfg
        self.object_id = object_id
        self.mapper = mapper or replace(cfg.mapping, seed=cfg.seed).setup()
        self.version = version
        self.stamp_ns = 0
        self._ids: dict[int, int] = {}
        """Graph keyframe id -> mapper keyframe id (keyframes whose images this process holds)."""
        self.known: set[int] = set(keyframe_ids)
        """Every keyframe id in the field, also those restored without images."""
        self._trust: Float32Array | None = None
        self._trust_version = -1
        self.last_stats: MappingStats | None = None
        self.owed_iterations = 0
        """Initial steps still to run (:meth:`settle`)."""

    # --- state -------------------------------------------------------------------------------------
    @property
    def field(self) -> GaussianField:
        """The object's Gaussian field."""
        return self.mapper.field

    @property
    def real_keyframes(self) -> dict[int, FloatArray]:
        """Graph id -> T_object_camera of the real keyframes with images here."""
        return {k: self.mapper.keyframe(m).T_object_camera for k, m in self._ids.items() if is_real_keyframe(k)}

    def keyframe(self, keyframe_id: int) -> Keyframe:
        """A keyframe by its graph id."""
        return self.mapper.keyframe(self._ids[keyframe_id])

    def has_images(self, keyframe_id: int) -> bool:
        """True when this process holds the keyframe's images (not only its id from a restored model)."""
        return keyframe_id in self._ids

    # --- steps -------------------------------------------------------------------------------------
    def start(self, initial: InitialKeyframes, stamp_ns: int = 0, should_stop: Callable[[], bool] | None = None,
              ) -> None:
        """Step 1: the first real view and the prior views, then the initial optimisation."""
        if initial.real is None:
            msg = f"object {self.object_id}: no real keyframe to start from"
            raise PipelineError(msg)
        if self.known:
            msg = f"object {self.object_id}: the model is already started"
            raise PipelineError(msg)
        self._add(FIRST_KEYFRAME_ID, initial.real)
        for k, vk in enumerate(initial.virtual, start=1):
            self._add(k, vk)
        self.stamp_ns = max(self.stamp_ns, stamp_ns)
        first = self.cfg.first_model_iterations
        now = first if 0 < first < self.cfg.init_iterations else self.cfg.init_iterations
        self.owed_iterations = self.cfg.init_iterations - now
        self._optimize(now, None, should_stop)

    def settle(self, should_stop: Callable[[], bool] | None = None) -> bool:
        """The initial steps :meth:`start` left for later; False = none were owed."""
        if not self.owed_iterations:
            return False
        self._optimize(self.owed_iterations, None, should_stop)
        self.owed_iterations = 0  # after the steps: until then the field is still the rough one
        return True

    def integrate(self, poses: KeyframePosesRecord | None, new: Mapping[int, Keyframe],
                  should_stop: Callable[[], bool] | None = None) -> bool:
        """Step 2: add accepted keyframes (at their refined poses), move the others; False = nothing changed.

        ``new`` holds the images of candidates; only those whose id appears in ``poses`` (the backend
        accepted them) are added. Without ``poses`` (no pose graph) every ``new`` keyframe is added as given.
        """
        refined = {} if poses is None else poses.poses
        added = 0
        for kf_id, kf in sorted(new.items()):
            if kf_id in self.known or (poses is not None and kf_id not in refined):
                continue
            T = refined.get(kf_id, kf.T_object_camera)
            self._add(kf_id, replace(kf, T_object_camera=np.asarray(T, np.float64)))
            added += 1
            if poses is not None:
                self.stamp_ns = max(self.stamp_ns, poses.stamp_ns)
        moved = self.update_poses({k: T for k, T in refined.items() if k not in new})
        if not added and not moved:
            return False
        # Initial steps still owed join this pass.
        self._optimize(self.cfg.keyframe_iterations + self.owed_iterations, self.cfg.keyframe_window, should_stop)
        self.owed_iterations = 0
        return True

    def update_poses(self, poses: Mapping[int, FloatArray]) -> int:
        """Take refined real-keyframe poses (the pose graph's); returns how many moved."""
        update = {}
        for k, T in poses.items():
            if k not in self._ids or not is_real_keyframe(k):
                continue
            m = self._ids[k]
            if not np.allclose(self.mapper.keyframe(m).T_object_camera, T, atol=1e-9):
                update[m] = np.asarray(T, np.float64)
        if update:
            self.mapper.update_keyframe_poses(update)
            self._trust_version = -1
        return len(update)

    def refine(self, iterations: int, window: int | None = None, *, final_lr_scale: float = 1.0) -> None:
        """Extra steps over the keyframes (the benchmark's final pass, or when the robot pauses)."""
        self._optimize(iterations, window, None, final_lr_scale)

    def restore_keyframe(self, keyframe_id: int, kf: Keyframe) -> None:
        """Put back a saved keyframe whose surface is already in the field (no densification)."""
        self._add(keyframe_id, kf, densify=False)

    def _add(self, keyframe_id: int, kf: Keyframe, *, densify: bool = True) -> None:
        self._ids[keyframe_id] = self.mapper.add_keyframe(kf, densify=densify)
        self.known.add(keyframe_id)

    def _optimize(self, iterations: int, window: int | None, should_stop: Callable[[], bool] | None,
                  final_lr_scale: float = 1.0) -> None:
        t0 = time.perf_counter()
        self._carve()
        supersede_prior(self.mapper, self.cfg.consistency)
        kwargs = {} if should_stop is None else {"should_stop": should_stop}
        self.last_stats = self.mapper.optimize(iterations, window, final_lr_scale=final_lr_scale, **kwargs)
        self._carve()
        self.version += 1
        log.debug("object %d: model v%d in %.2f s", self.object_id, self.version, time.perf_counter() - t0)

    def _carve(self) -> None:
        """Step 3."""
        removed = consistency_pass(self.mapper, self.cfg.consistency, self.cfg.carve_tolerance_m)
        if removed:
            self._trust_version = -1
            log.debug("object %d: free-space carving removed %d Gaussians", self.object_id, removed)

    # --- output ------------------------------------------------------------------------------------
    def trust(self) -> Float32Array:
        """Step 4: (N,) trust of each Gaussian of the current field."""
        if self._trust is not None and self._trust_version == self.version and len(self._trust) == self.field.num:
            return self._trust
        means = self.field.to_arrays().means.astype(np.float64)
        trust = np.full(len(means), self.cfg.prior_point_weight, np.float32)
        for T_oc_id, T_oc in self.real_keyframes.items():
            kf = self.keyframe(T_oc_id)
            u, v, z, ok = pixels_in_view(means, T_oc, kf.intrinsics)
            d = np.zeros(len(z))
            d[ok] = np.where(kf.mask[v[ok], u[ok]], kf.depth[v[ok], u[ok]], 0.0)
            trust[ok & (d > 0) & (np.abs(z - d) < self.cfg.measured_tolerance_m)] = 1.0
        self._trust, self._trust_version = trust, self.version
        return trust

    def record(self) -> ModelRecord:
        """The current model, versioned, with its trust (what ``unpose/gaussian_fields`` carries)."""
        trust = self.trust() if self.real_keyframes else None
        return ModelRecord(self.object_id, self.version, self.field.to_arrays(), trust, self.stamp_ns,
                           tuple(sorted(self.known)))
