"""Score completion hypotheses against the observation: free space, silhouette and plausibility.

A generated point contradicts the input view when it would have been seen:

- inside the (slightly dilated) mask, in front of the observed depth by more than
  ``free_space_tol_m + 3 sigma(z)`` (free space: the camera saw past it);
- outside the mask, unless an observed surface lies in front of it there (it would have been part
  of the object's silhouette; behind another surface it is occluded and fine). Pixels outside the
  mask without depth count as contradicting (the segmenter saw no object there).

Points behind the observed surface inside the mask are occluded and never contradict. Points that
project outside the image carry no evidence. Plausibility prefers completions that cover the
directions around their centre (the unseen side) with little hidden depth beyond the visible one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

if TYPE_CHECKING:
    from unpose_core.interfaces import FloatArray
    from unpose_core.prior.embedded.config import ScoringConfig
    from unpose_core.prior.embedded.hypotheses import Family, Hypothesis
    from unpose_core.prior.embedded.observation import ObservedCloud
    from unpose_core.prior.interface import BoolArray

_COVERAGE_SAMPLES = 4000


@dataclass(frozen=True)
class HypothesisScore:
    """How well one hypothesis agrees with the observation (lower ``score`` is better)."""

    name: str
    """The hypothesis' name."""
    family: Family
    """The hypothesis' family."""
    violation: float
    """Fraction of generated points that contradict the input view (0 for ``none``)."""
    coverage: float
    """Fraction of directions around the hypothesis' centre that hold points, 0-1."""
    hidden_depth: float
    """Depth extent beyond the visible one along the view ray, per lateral extent."""
    support: float
    """Fraction of observed points that generated points reproduce (evidence for a symmetry), 0-1."""
    score: float
    """``violation_weight * violation + coverage_weight * (1 - coverage) + depth_weight * hidden_depth
    - support_weight * support + family_penalty``."""
    generated: int
    """Number of generated points before carving."""


class SilhouetteTest:
    """Per-point free-space and silhouette test against one input view (precomputed image lookups)."""

    def __init__(self, obs: ObservedCloud, cfg: ScoringConfig) -> None:
        """Precompute the dilated mask of ``obs`` for ``cfg``."""
        self.obs = obs
        self.cfg = cfg
        m = cfg.silhouette_margin_px
        self.near_mask = ndimage.binary_dilation(obs.mask, iterations=m) if m > 0 else obs.mask

    def violations(self, points: FloatArray) -> BoolArray:
        """(N,) True where a point (input frame, metres) contradicts the input view."""
        intr, depth = self.obs.intrinsics, self.obs.depth
        z = points[:, 2]
        out = np.zeros(len(points), dtype=bool)
        front = z > 1e-6
        u = np.full(len(points), -1, dtype=np.int64)
        v = np.full(len(points), -1, dtype=np.int64)
        u[front] = np.rint(points[front, 0] * intr.fx / z[front] + intr.cx).astype(np.int64)
        v[front] = np.rint(points[front, 1] * intr.fy / z[front] + intr.cy).astype(np.int64)
        inside = front & (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
        idx = np.flatnonzero(inside)
        seen = depth[v[idx], u[idx]].astype(np.float64)  # observed depth where each point projects
        zi = z[idx]
        tol = self.cfg.free_space_tol_m + 3.0 * self.obs.sigma(np.where(seen > 0, seen, zi))
        in_mask = self.near_mask[v[idx], u[idx]]
        seen_through = (seen > 0) & (zi < seen - tol)  # the camera saw a surface behind this point
        occluded = (seen > 0) & (zi + tol > seen)  # an observed surface hides this point
        out[idx] = np.where(in_mask, seen_through, ~occluded)
        # behind the camera: the camera saw what is in front of it; such points are implausible
        out[~front] = True
        return out


def _strided(points: FloatArray, n: int) -> FloatArray:
    return points[:: len(points) // n + 1] if len(points) > n else points


def coverage(points: FloatArray, bins_z: int = 8, bins_phi: int = 12) -> float:
    """Share of the directions around the centroid that hold at least one point (strided sample).

    Directions are equal-area cells: ``bins_z`` bands of cos(theta) times ``bins_phi`` sectors.
    """
    points = _strided(points, _COVERAGE_SAMPLES)
    q = points - points.mean(axis=0)
    r = np.maximum(np.linalg.norm(q, axis=1), 1e-12)
    iz = np.clip(((q[:, 2] / r + 1.0) * 0.5 * bins_z).astype(np.int64), 0, bins_z - 1)
    ip = np.clip(((np.arctan2(q[:, 1], q[:, 0]) + np.pi) / (2 * np.pi) * bins_phi).astype(np.int64), 0, bins_phi - 1)
    return float(len(np.unique(iz * bins_phi + ip)) / (bins_z * bins_phi))


def support(observed: FloatArray, generated: FloatArray, tol: float, min_novelty: float) -> float:
    """Share of ``observed`` points that ``generated`` points reproduce (within ``tol``), if they add surface.

    A symmetry that maps the visible surface onto itself only (a mirror plane through a flat face)
    reproduces everything and completes nothing: the share is scaled by ``novelty / min_novelty`` (at
    most 1), where novelty is the share of generated points farther than ``tol`` from every observed one.
    """
    if len(generated) == 0:
        return 0.0
    obs_s, gen_s = _strided(observed, _COVERAGE_SAMPLES), _strided(generated, _COVERAGE_SAMPLES)
    d_og, _ = cKDTree(generated).query(obs_s, k=1, distance_upper_bound=tol)
    d_go, _ = cKDTree(observed).query(gen_s, k=1, distance_upper_bound=tol)
    novelty = float((~np.isfinite(d_go)).mean())
    return float(np.isfinite(d_og).mean()) * min(1.0, novelty / max(min_novelty, 1e-9))


def score_hypothesis(h: Hypothesis, test: SilhouetteTest, lateral: float) -> tuple[HypothesisScore, Hypothesis]:
    """Score ``h`` and carve it: the returned hypothesis has its contradicting generated points removed."""
    cfg, obs = test.cfg, test.obs
    bad = np.zeros(len(h.points), dtype=bool)
    gen = ~h.observed
    n_gen = int(gen.sum())
    if n_gen:
        bad[gen] = test.violations(h.points[gen])
    violation = float(bad.sum() / n_gen) if n_gen else 0.0
    carved = h.subset(~bad)
    along_obs = np.percentile(obs.points @ obs.ray, 99.0)
    along = np.percentile(carved.points @ obs.ray, 99.0)
    hidden = max(float(along - along_obs), 0.0) / lateral
    cov = coverage(carved.points)
    tol = cfg.support_spacing * obs.spacing + 3.0 * float(np.median(obs.sigma(obs.points[:, 2])))
    sup = support(obs.points, carved.generated, tol, cfg.min_novelty)
    s = (cfg.violation_weight * violation + cfg.coverage_weight * (1.0 - cov) + cfg.depth_weight * hidden
         - cfg.support_weight * sup + dict(cfg.family_penalty).get(h.family, 0.0))
    return HypothesisScore(h.name, h.family, violation, cov, hidden, sup, float(s), n_gen), carved
