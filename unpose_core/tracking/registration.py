"""Global registration: icosphere x in-plane rotation hypotheses, scored, the best few refined.

1. Rotations: 42 icosphere viewpoints x 6 in-plane rolls (FoundationPose's set) by default.
2. Translation per rotation: put the centroid of the model's camera-facing points on the observed
   cloud's centroid (the observed cloud is only the visible side, so the model's centre would sit
   too close to the camera).
3. Score all by render-and-compare on the coarse grid; keep the best few distinct ones (plus any
   caller-given guesses, such as the last tracked pose); refine each with ICP; rescore on the fine
   grid; the best wins.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from unpose_core.geometry.pointcloud import rotation_angle_deg
from unpose_core.tracking.hypotheses import rotation_hypotheses
from unpose_core.tracking.icp import IcpConfig, ModelIcp
from unpose_core.tracking.scoring import Scores, ScoringConfig, score_poses

if TYPE_CHECKING:
    from collections.abc import Sequence

    from unpose_core.interfaces import FloatArray
    from unpose_core.tracking.observation import ObjectObservation
    from unpose_core.tracking.types import ObjectModel


@dataclass(frozen=True)
class RegistrationConfig:
    """Hypothesis set and how many survive to refinement."""

    icosphere_subdivisions: int = 1
    """1 = 42 viewpoints, 2 = 162."""
    in_plane: int = 6
    """In-plane rotations per viewpoint."""
    quick_icp: IcpConfig = field(default_factory=lambda: IcpConfig(distances=(0.15, 0.06), iterations=(6, 6),
                                                                     weighted=False, table_cells_per_diameter=40))
    """Short ICP run on every hypothesis before scoring (a 15-30 deg start converges; scoring the raw
    hypotheses would rank the right basin below lucky near-misses)."""
    quick_icp_points: int = 400
    """Observed points used by the quick ICP."""
    refine_top_k: int = 6
    """Distinct best-scoring hypotheses refined with ICP."""
    distinct_deg: float = 25.0
    """Two hypotheses closer than this in rotation count as one."""
    icp: IcpConfig = field(default_factory=lambda: IcpConfig(max_points=1500))
    """Refinement of the best few (all together, on up to 1500 observed points)."""
    scoring: ScoringConfig = field(default_factory=ScoringConfig)


@dataclass(frozen=True)
class Registration:
    """The winning pose and what it scored."""

    T_camera_object: FloatArray
    score: float
    inlier_ratio: float
    violation_ratio: float
    icp_fitness: float
    hypotheses: int
    seconds: float


def visible_centroid(model: ObjectModel, R: FloatArray, view_dir: FloatArray) -> FloatArray:
    """(H, 3) centroid, rotated into the camera, of the model points facing a camera along ``view_dir``."""
    # n_rotated . view_dir = n . (R^T view_dir), and the mean of rotated points is the rotated mean:
    # (M, 3) x (3, H) and (H, M) x (M, 3) products instead of rotating every point for every hypothesis.
    facing = (model.normals @ (R.transpose(0, 2, 1) @ view_dir).T).T < 0.0  # (H, M)
    w = facing.astype(np.float64)
    cnt = w.sum(axis=1, keepdims=True)
    mean_vis = (w @ model.points) / np.maximum(cnt, 1.0)
    mean_obj = np.where(cnt > 0, mean_vis, model.points.mean(axis=0))
    centres: FloatArray = np.einsum("hij,hj->hi", R, mean_obj)
    return centres


class Registrar:
    """Registers one model against observations."""

    def __init__(self, model: ObjectModel, cfg: RegistrationConfig | None = None) -> None:
        """Precompute the rotation set and the model's ICP index."""
        self.cfg = cfg or RegistrationConfig()
        self.model = model
        self.rotations = rotation_hypotheses(self.cfg.icosphere_subdivisions, self.cfg.in_plane)
        self.icp = ModelIcp(model, self.cfg.icp)
        self.quick_icp = ModelIcp(model, self.cfg.quick_icp)
        stride = max(1, len(model.points) // 1500)
        self._coarse_model = replace(model, points=model.points[::stride], normals=model.normals[::stride],
                                     colors=model.colors[::stride],
                                     weights=None if model.weights is None else model.weights[::stride])

    def hypotheses(self, obs: ObjectObservation) -> FloatArray:
        """(H, 4, 4) initial poses for ``obs``."""
        c = obs.centroid
        view_dir = c / np.linalg.norm(c)
        R = self.rotations
        t = c[None] - visible_centroid(self._coarse_model, R, view_dir)
        T = np.tile(np.eye(4), (len(R), 1, 1))
        T[:, :3, :3] = R
        T[:, :3, 3] = t
        return T

    def _distinct_best(self, T: FloatArray, scores: Scores) -> list[int]:
        picked: list[int] = []
        for i in np.argsort(-scores.ranking):
            if all(rotation_angle_deg(T[i, :3, :3], T[j, :3, :3]) > self.cfg.distinct_deg for j in picked):
                picked.append(int(i))
            if len(picked) >= self.cfg.refine_top_k:
                break
        return picked

    def register(self, obs: ObjectObservation, guesses: Sequence[FloatArray] = ()) -> Registration:
        """Best pose of the model in ``obs``; ``guesses`` (e.g. the last pose) compete with the hypotheses."""
        t0 = time.perf_counter()
        T = self.hypotheses(obs)
        stride = max(1, len(obs.points) // self.cfg.quick_icp_points)
        few = obs.points[::stride]
        T = self.quick_icp.refine_many(few, T).T_camera_object
        coarse = score_poses(self._coarse_model, T, obs, cfg=self.cfg.scoring)
        candidates = [T[i] for i in self._distinct_best(T, coarse)] + [np.asarray(g, dtype=np.float64) for g in guesses]
        fit = self.icp.refine_many(obs.points, np.stack(candidates))
        fine = score_poses(self.model, fit.T_camera_object, obs, fine=True, cfg=self.cfg.scoring)
        best = int(np.argmax(fine.ranking))
        return Registration(fit.T_camera_object[best], float(fine.score[best]), float(fine.inlier_ratio[best]),
                            float(fine.violation_ratio[best]), float(fit.fitness[best]), len(T) + len(guesses),
                            time.perf_counter() - t0)
