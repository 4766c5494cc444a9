"""Render-and-compare scoring of many pose hypotheses at once on the observation's grid.

The model's surface points are projected into the grid with a z-buffer (front-facing points only, so
the far side does not leak through the gaps between samples). A cell of the observed object is
*explained* when the model's nearest point lies within ``tol`` of the observed depth; the model
*violates free space* where it would be seen in front of the observed scene outside the object's
mask. Points behind the observed scene are occluded and cost nothing, so occluded objects still
score well.

    score = explained / (observed object cells + violations)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np
import torch
import torch.nn.functional as F

if TYPE_CHECKING:
    from unpose_core.interfaces import Float32Array, FloatArray
    from unpose_core.tracking.observation import GridView, ObjectObservation
    from unpose_core.tracking.types import ObjectModel


@dataclass(frozen=True)
class ScoringConfig:
    """Weights and tolerances of the render-and-compare score."""

    depth_tol_fraction: float = 0.06
    """Depth agreement tolerance as a fraction of the model's diameter ..."""
    depth_tol_range_m: tuple[float, float] = (0.006, 0.02)
    """... clipped to this range, metres."""
    unknown_depth_violation: float = 0.5
    """Weight of a model cell outside the mask where the scene has no depth (sensor holes are common)."""
    color_weight: float = 0.5
    """Share of the score that needs colour agreement: ``score = geometric * (1 - w + w * colour inliers)``."""
    color_tol: float = 0.12
    """A cell's colours agree when their mean-removed difference (mean over RGB, in [0, 1]) is below this."""
    max_points: int = 6000
    """Model points used per hypothesis (evenly strided)."""
    unmeasured_credit: float = 1.0
    """For ranking hypotheses, a cell explained by model points that no real keyframe measured (the
    prior's guesses, ``ObjectModel.weights`` < 1) counts this much instead of 1. A completed hidden
    side that mirrors the seen one explains a view as well as the measured side does, so a pose
    flipped onto the guess ties with the right one; below 1 the measured side wins such ties. That
    pays when the camera keeps seeing the side it first saw (LM-O, one reference: 0.5 lifts ADD AUC
    from 55.5 to 67.9) and costs when it circles the object (synthetic orbits: 81.6 -> 60.6, the
    hidden side is then often the one in view), so the default is 1."""


@dataclass(frozen=True)
class Scores:
    """Per-hypothesis scores."""

    score: FloatArray
    """(H,) total score in [0, 1]."""
    inlier_ratio: FloatArray
    """(H,) explained / observed object cells."""
    violation_ratio: FloatArray
    """(H,) weighted free-space violations / observed object cells."""
    color_error: FloatArray
    """(H,) mean-removed colour error of the explained cells in [0, 1]."""
    ranking: FloatArray
    """(H,) ``score`` with unmeasured cells credited ``unmeasured_credit`` (registration ranks by it)."""


def depth_tolerance(model: ObjectModel, cfg: ScoringConfig) -> float:
    """Depth agreement tolerance for ``model``, metres."""
    lo, hi = cfg.depth_tol_range_m
    return float(np.clip(cfg.depth_tol_fraction * model.diameter, lo, hi))


def _model_tensors(model: ObjectModel, max_points: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Points, normals and (colour, trust) of every ``stride``-th model point as float32 tensors."""
    stride = max(1, len(model.points) // max_points)
    P = torch.as_tensor(model.points[::stride], dtype=torch.float32)
    N = torch.as_tensor(model.normals[::stride], dtype=torch.float32)
    trust = np.ones(len(P)) if model.weights is None else np.minimum(model.weights[::stride], 1.0)
    C = torch.cat([torch.as_tensor(model.colors[::stride], dtype=torch.float32) / 255.0,
                   torch.as_tensor(trust, dtype=torch.float32)[:, None]], dim=1)
    return P, N, C


def _zbuffer(model: ObjectModel, R: torch.Tensor, t: torch.Tensor, obs: ObjectObservation, grid: GridView,
             max_points: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(H, G, G) nearest depth (inf = empty) and (H, G, G, 4) colour and trust weight of the winning points."""
    P, N, C = model.derived(("scoring_tensors", max_points), lambda: _model_tensors(model, max_points))
    X = torch.einsum("hij,mj->hmi", R, P) + t[:, None, :]  # (H, M, 3) camera frame
    n_cam = torch.einsum("hij,mj->hmi", R, N)
    facing = (n_cam * X).sum(-1) < 0.0
    z = X[..., 2]
    intr = obs.intrinsics
    zc = z.clamp_min(1e-6)
    u = (intr.fx * X[..., 0] / zc + intr.cx - grid.x0) / grid.cell_px
    v = (intr.fy * X[..., 1] / zc + intr.cy - grid.y0) / grid.cell_px
    # Pixel centres sit at integer coordinates: cell j spans [x0 + j * cell, x0 + (j + 1) * cell).
    j, i = torch.floor(u + 0.5 / grid.cell_px), torch.floor(v + 0.5 / grid.cell_px)
    G = grid.size
    ok = facing & (z > 1e-3) & (i >= 0) & (i < G) & (j >= 0) & (j < G)
    H = R.shape[0]
    h_idx = torch.arange(H)[:, None].expand_as(z)
    flat = (h_idx * G * G + i.clamp(0, G - 1).long() * G + j.clamp(0, G - 1).long())[ok]
    zs = z[ok]
    zbuf = torch.full((H * G * G,), float("inf"))
    zbuf.scatter_reduce_(0, flat, zs, reduce="amin")
    win = zs <= zbuf[flat] + 1e-6
    col = torch.zeros((H * G * G, 4))
    cnt = torch.zeros(H * G * G)
    col.index_add_(0, flat[win], C[None].expand(H, -1, -1)[ok][win])
    cnt.index_add_(0, flat[win], torch.ones(int(win.sum())))
    col = col / cnt.clamp_min(1.0)[:, None]
    zbuf = zbuf.view(H, G, G)
    col = col.view(H, G, G, 4)
    # Close single-cell gaps between samples (not the outline: a cell needs 5 of 8 occupied neighbours).
    occ = torch.isfinite(zbuf).float()
    neighbours = F.avg_pool2d(occ[:, None], 3, 1, 1, count_include_pad=True)[:, 0] * 9.0 - occ
    zmin = -F.max_pool2d(-torch.where(torch.isfinite(zbuf), zbuf, torch.tensor(1e6))[:, None], 3, 1, 1)[:, 0]
    fill = (occ == 0) & (neighbours >= 5)
    zbuf = torch.where(fill, zmin, zbuf)
    col_f = F.avg_pool2d((col * occ[..., None]).permute(0, 3, 1, 2), 3, 1, 1).permute(0, 2, 3, 1)
    cnt_f = F.avg_pool2d(occ[:, None], 3, 1, 1)[:, 0].clamp_min(1e-6)
    col = torch.where(fill[..., None], col_f / cnt_f[..., None], col)
    return zbuf, col


def _zbuffer_numpy(model: ObjectModel, T: FloatArray, obs: ObjectObservation, grid: GridView,
                   max_points: int) -> tuple[Float32Array, Float32Array]:
    """:func:`_zbuffer` in numpy, for a few poses (same cells, same values).

    For one pose torch's per-operation overhead (about 5 ms for the ~60 small operations) is most of
    the cost; numpy needs about 1 ms.
    """
    stride = max(1, len(model.points) // max_points)
    P, N = model.points[::stride].astype(np.float32), model.normals[::stride].astype(np.float32)
    trust = np.ones(len(P)) if model.weights is None else np.minimum(model.weights[::stride], 1.0)
    C = np.concatenate([model.colors[::stride].astype(np.float32) / 255.0, trust.astype(np.float32)[:, None]], 1)
    R, t = T[:, :3, :3].astype(np.float32), T[:, :3, 3].astype(np.float32)
    X = np.matmul(P[None], R.transpose(0, 2, 1)) + t[:, None, :]
    facing = (np.matmul(N[None], R.transpose(0, 2, 1)) * X).sum(-1) < 0.0
    z = X[..., 2]
    intr = obs.intrinsics
    zc = np.maximum(z, 1e-6)
    u = (intr.fx * X[..., 0] / zc + intr.cx - grid.x0) / grid.cell_px
    v = (intr.fy * X[..., 1] / zc + intr.cy - grid.y0) / grid.cell_px
    j, i = np.floor(u + 0.5 / grid.cell_px), np.floor(v + 0.5 / grid.cell_px)
    G, H = grid.size, len(T)
    ok = facing & (z > 1e-3) & (i >= 0) & (i < G) & (j >= 0) & (j < G)
    h_idx = np.broadcast_to(np.arange(H)[:, None], z.shape)
    flat = (h_idx * G * G + np.clip(i, 0, G - 1).astype(np.int64) * G + np.clip(j, 0, G - 1).astype(np.int64))[ok]
    zs = z[ok]
    zflat = np.full(H * G * G, np.inf, np.float32)
    np.minimum.at(zflat, flat, zs)
    win = zs <= zflat[flat] + 1e-6
    colors = np.broadcast_to(C[None], (H, *C.shape))[ok][win]
    cnt = np.bincount(flat[win], minlength=H * G * G).astype(np.float32)
    summed = np.stack([np.bincount(flat[win], weights=colors[:, k], minlength=H * G * G) for k in range(4)], axis=1)
    col = (summed / np.maximum(cnt, 1.0)[:, None]).astype(np.float32).reshape(H, G, G, 4)
    zbuf = zflat.reshape(H, G, G)
    occ = np.isfinite(zbuf).astype(np.float32)
    box = np.ones((3, 3), np.float32)
    fill = np.empty(zbuf.shape, bool)
    col_f, cnt_f, zmin = np.empty_like(col), np.empty_like(zbuf), np.empty_like(zbuf)
    for h in range(H):  # OpenCV's 3x3 filters = torch's pools with zero padding (min: padding ignored)
        box_sum = cv2.filter2D(occ[h], -1, box, borderType=cv2.BORDER_CONSTANT)
        fill[h] = (occ[h] == 0) & (box_sum - occ[h] >= 5)
        zmin[h] = cv2.erode(np.where(np.isfinite(zbuf[h]), zbuf[h], np.float32(1e6)), box,
                            borderType=cv2.BORDER_CONSTANT, borderValue=1e30)
        cnt_f[h] = np.maximum(box_sum / 9.0, 1e-6)
        col_f[h] = cv2.filter2D(col[h] * occ[h][..., None], -1, box, borderType=cv2.BORDER_CONSTANT) / 9.0
    out_z: Float32Array = np.where(fill, zmin, zbuf)
    out_c: Float32Array = np.where(fill[..., None], col_f / cnt_f[..., None], col)
    return out_z, out_c


def _zbuffers(model: ObjectModel, T: FloatArray, obs: ObjectObservation, grid: GridView, max_points: int,
              ) -> tuple[Float32Array, Float32Array]:
    """(H, G, G) depth and (H, G, G, 4) colour and trust of the rendered model, numpy arrays."""
    if len(T) <= NUMPY_MAX_POSES:
        return _zbuffer_numpy(model, T, obs, grid, max_points)
    with torch.no_grad():
        R = torch.as_tensor(T[:, :3, :3], dtype=torch.float32)
        t = torch.as_tensor(T[:, :3, 3], dtype=torch.float32)
        z_r, c_w = _zbuffer(model, R, t, obs, grid, max_points)
    return z_r.numpy(), c_w.numpy()


NUMPY_MAX_POSES = 8
"""Up to this many poses (tracking's health check, registration's finalists) render in numpy; more
(registration's 252 hypotheses) in torch, batched (numpy is slower there)."""


def score_poses(model: ObjectModel, T_camera_object: FloatArray, obs: ObjectObservation, *,
                fine: bool = False, cfg: ScoringConfig | None = None, chunk: int = 64) -> Scores:
    """Score (H, 4, 4) poses of ``model`` against ``obs`` (coarse grid by default)."""
    cfg = cfg or ScoringConfig()
    grid = obs.fine if fine else obs.coarse
    T = np.asarray(T_camera_object, dtype=np.float64).reshape(-1, 4, 4)
    tol = depth_tolerance(model, cfg)
    z_o, m_o, c_o = grid.depth, grid.mask, grid.color
    n_obs = float(max(m_o.sum(), 1))
    parts: list[tuple[FloatArray, ...]] = []
    for k in range(0, len(T), chunk):
        z_r, c_w = _zbuffers(model, T[k:k + chunk], obs, grid, cfg.max_points)
        c_r, trust = c_w[..., :3], c_w[..., 3]
        occ = np.isfinite(z_r)
        explained = occ & m_o & (np.abs(z_r - z_o) < tol)
        in_front = occ & (z_o > 0) & (z_r < z_o - tol)
        unknown = occ & ~m_o & (z_o <= 0)
        violations = in_front.sum((1, 2)) + cfg.unknown_depth_violation * unknown.sum((1, 2))
        n_exp = explained.sum((1, 2)).astype(np.float64)
        # Colour: compare after removing each side's mean over the explained cells (lighting differs).
        w = explained[..., None].astype(np.float32)
        denom = np.maximum(w.sum((1, 2)), 1.0)
        mean_r = (c_r * w).sum((1, 2)) / denom
        mean_o = (c_o[None] * w).sum((1, 2)) / denom
        diff = np.abs((c_r - mean_r[:, None, None]) - (c_o[None] - mean_o[:, None, None])) * w
        cell_err = diff.mean(-1)
        color_err = np.clip(cell_err.sum((1, 2)) / denom[:, 0], 0, 1)
        color_inliers = ((cell_err < cfg.color_tol) & explained).sum((1, 2)) / np.maximum(n_exp, 1.0)
        colour_factor = 1.0 - cfg.color_weight + cfg.color_weight * color_inliers
        score = n_exp / (n_obs + violations) * colour_factor
        measured = trust >= 1.0 - 1e-6
        credit = np.where(measured, 1.0, cfg.unmeasured_credit) * explained
        ranking = credit.sum((1, 2)) / (n_obs + violations) * colour_factor
        parts.append((score, n_exp / n_obs, violations / n_obs, color_err, ranking))
    cat = [np.concatenate(p).astype(np.float64) for p in zip(*parts, strict=True)]
    return Scores(*cat)
