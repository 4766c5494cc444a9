"""The inner loop of point-to-plane ICP: one coarse-to-fine stage for H poses of one observed cloud.

Two implementations of one function, :func:`icp_stage`:
- ``numba``: compiled, pose by pose: one pass over the points transforms them, looks up the closest
  model point, applies the Tukey weight and accumulates ``J^T W J``; then the 6x6 solve, the update
  and the convergence test, with no Python between iterations. Registration runs 252 poses x 400
  points x 12 iterations: 436 ms in numpy (a dozen (H, N, 3) temporaries per step), under 100 ms
  compiled; tracking's 20 iterations on one pose cost 1.4 ms instead of 8 (Python overhead per step).
- ``numpy``: the same arithmetic vectorised over the poses, used when numba is absent or
  ``UNPOSE_KERNELS=numpy`` (the tests check both give the same poses).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from unpose_core.interfaces import FloatArray
    from unpose_core.tracking.closest_point import ClosestPointTable

try:
    import numba
except ImportError:  # pragma: no cover - numba is a dependency; the fallback is for trimmed installs
    numba = None  # type: ignore[assignment]

# The compiled functions below take plain arrays and scalars (numba's types); mypy does not look into them.


@dataclass(frozen=True)
class NormalEquations:
    """Per pose: ``A x = -b`` is the Gauss-Newton step; counts and residuals for the fit's quality."""

    A: FloatArray
    """(H, 6, 6) ``J^T W J``."""
    b: FloatArray
    """(H, 6) ``J^T W r``."""
    matched: FloatArray
    """(H,) observed points with a model point within the correspondence distance."""
    sse: FloatArray
    """(H,) sum of squared point-to-plane residuals of the matched points."""


def backend() -> str:
    """``numba`` when it is importable and not switched off by ``UNPOSE_KERNELS=numpy``."""
    if numba is None or os.environ.get("UNPOSE_KERNELS", "").lower() == "numpy":
        return "numpy"
    return "numba"


def _numpy(Q: FloatArray, R: FloatArray, t: FloatArray, table: ClosestPointTable, normals: FloatArray,
           trust: FloatArray, distance: float, c: float) -> NormalEquations:
    Y = np.matmul(Q[None], R.transpose(0, 2, 1)) + t[:, None, :]
    _, j = table.query(Y, distance)
    ok = j >= 0
    jj = np.where(ok, j, 0)
    p = np.where(ok[..., None], table.points[jj], 0.0)
    n = np.where(ok[..., None], normals[jj], 0.0)
    r = ((Y - p) * n).sum(axis=2)
    w = np.where(ok & (np.abs(r) < c), (1.0 - (r / c) ** 2) ** 2, 0.0) * trust[jj]
    J = np.concatenate([np.cross(Y, n), n], axis=2)  # d r / d (omega, v), left increment
    Jw = J * w[..., None]
    A = np.matmul(Jw.transpose(0, 2, 1), J)
    b = np.matmul(Jw.transpose(0, 2, 1), r[..., None])[..., 0]
    return NormalEquations(A, b, ok.sum(axis=1).astype(np.float64), (np.where(ok, r, 0.0) ** 2).sum(axis=1))


def _maybe_jit(fn):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202 - a numba dispatcher or fn
    """Compiled on first call when numba is there (cached on disk); plain Python otherwise (unused then)."""
    return numba.njit(cache=True, nogil=True)(fn) if numba is not None else fn


@_maybe_jit
def _pose_equations(Q, R, t, origin, inv_cell, clip_hi, strides, table, P, N, trust, dist, c, A, b):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202, PLR0915
    """Fill ``A`` (6, 6) and ``b`` (6,) for one pose; returns (matched points, their squared residuals)."""
    dist2 = dist * dist
    # Scalar accumulators, not an array: the compiler keeps them out of memory.
    a0 = a1 = a2 = a3 = a4 = a5 = a6 = a7 = a8 = a9 = a10 = a11 = a12 = a13 = a14 = a15 = a16 = a17 = 0.0
    a18 = a19 = a20 = b0 = b1 = b2 = b3 = b4 = b5 = count = squares = 0.0
    r00, r01, r02, r10, r11, r12 = R[0, 0], R[0, 1], R[0, 2], R[1, 0], R[1, 1], R[1, 2]
    r20, r21, r22, t0, t1, t2 = R[2, 0], R[2, 1], R[2, 2], t[0], t[1], t[2]
    for k in range(Q.shape[0]):
        q0, q1, q2 = Q[k, 0], Q[k, 1], Q[k, 2]
        y0 = r00 * q0 + r01 * q1 + r02 * q2 + t0
        y1 = r10 * q0 + r11 * q1 + r12 * q2 + t1
        y2 = r20 * q0 + r21 * q1 + r22 * q2 + t2
        cx = min(max((y0 - origin[0]) * inv_cell + 1.0, 0.0), clip_hi[0])
        cy = min(max((y1 - origin[1]) * inv_cell + 1.0, 0.0), clip_hi[1])
        cz = min(max((y2 - origin[2]) * inv_cell + 1.0, 0.0), clip_hi[2])
        j = table[int(cx) * strides[0] + int(cy) * strides[1] + int(cz)]
        if j < 0:
            continue
        d0, d1, d2 = y0 - P[j, 0], y1 - P[j, 1], y2 - P[j, 2]
        if d0 * d0 + d1 * d1 + d2 * d2 > dist2:
            continue
        n0, n1, n2 = N[j, 0], N[j, 1], N[j, 2]
        r = d0 * n0 + d1 * n1 + d2 * n2
        count += 1.0
        squares += r * r
        if abs(r) >= c:
            continue
        u = 1.0 - (r / c) * (r / c)
        w = u * u * trust[j]
        g0, g1, g2 = y1 * n2 - y2 * n1, y2 * n0 - y0 * n2, y0 * n1 - y1 * n0
        w0, w1, w2, w3, w4, w5 = w * g0, w * g1, w * g2, w * n0, w * n1, w * n2
        a0 += w0 * g0
        a1 += w0 * g1
        a2 += w0 * g2
        a3 += w0 * n0
        a4 += w0 * n1
        a5 += w0 * n2
        a6 += w1 * g1
        a7 += w1 * g2
        a8 += w1 * n0
        a9 += w1 * n1
        a10 += w1 * n2
        a11 += w2 * g2
        a12 += w2 * n0
        a13 += w2 * n1
        a14 += w2 * n2
        a15 += w3 * n0
        a16 += w3 * n1
        a17 += w3 * n2
        a18 += w4 * n1
        a19 += w4 * n2
        a20 += w5 * n2
        b0 += w0 * r
        b1 += w1 * r
        b2 += w2 * r
        b3 += w3 * r
        b4 += w4 * r
        b5 += w5 * r
    upper = (a0, a1, a2, a3, a4, a5, a6, a7, a8, a9, a10, a11, a12, a13, a14, a15, a16, a17, a18, a19, a20)
    k = 0
    for u_ in range(6):
        for v_ in range(u_, 6):
            A[u_, v_] = upper[k]
            A[v_, u_] = upper[k]
            k += 1
    b[0], b[1], b[2], b[3], b[4], b[5] = b0, b1, b2, b3, b4, b5
    return count, squares


@_maybe_jit
def _exp_twist(x, out):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202
    """``out`` (4, 4) = exp of the twist ``x = (omega, v)``."""
    wx, wy, wz = x[0], x[1], x[2]
    theta = np.sqrt(wx * wx + wy * wy + wz * wz)
    K = np.array([[0.0, -wz, wy], [wz, 0.0, -wx], [-wy, wx, 0.0]])
    KK = K @ K
    if theta < 1e-10:
        a, bb, cc = 1.0, 0.5, 1.0 / 6.0
    else:
        a = np.sin(theta) / theta
        bb = (1.0 - np.cos(theta)) / (theta * theta)
        cc = (theta - np.sin(theta)) / (theta * theta * theta)
    eye = np.eye(3)
    Rm = eye + a * K + bb * KK
    V = eye + bb * K + cc * KK
    out[:, :] = 0.0
    out[:3, :3] = Rm
    out[:3, 3] = V @ x[3:]
    out[3, 3] = 1.0


@_maybe_jit
def _stage_compiled(Q, T_oc, origin, inv_cell, clip_hi, strides, table, P, N, trust, dist, c, iterations,  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202
                    converged_rad, converged_m, fitness, rmse):  # noqa: ANN001
    """One ICP stage for every pose of ``T_oc`` (updated in place), pose by pose: each stops when it converges."""
    A = np.zeros((6, 6))
    b = np.zeros(6)
    step = np.zeros((4, 4))
    reg = 1e-9 * np.eye(6)
    for h in range(T_oc.shape[0]):
        for _ in range(iterations):
            R = np.ascontiguousarray(T_oc[h, :3, :3])
            t = np.ascontiguousarray(T_oc[h, :3, 3])
            count, squares = _pose_equations(Q, R, t, origin, inv_cell, clip_hi, strides, table, P, N, trust,
                                             dist, c, A, b)
            fitness[h] = count / Q.shape[0]
            if count < 6:
                rmse[h] = np.inf
                break
            rmse[h] = np.sqrt(squares / count)
            x = -np.linalg.solve(A + reg, b)
            _exp_twist(x, step)
            T_oc[h] = step @ T_oc[h]
            if np.sqrt(x[0] ** 2 + x[1] ** 2 + x[2] ** 2) < converged_rad and np.sqrt(
                    x[3] ** 2 + x[4] ** 2 + x[5] ** 2) < converged_m:
                break


def icp_stage(Q: FloatArray, T_oc: FloatArray, table: ClosestPointTable, normals: FloatArray, trust: FloatArray,
              distance: float, tukey_c: float, iterations: int, converged_rad: float, converged_m: float,
              kernel: str | None = None) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Run one ICP stage on (H, 4, 4) object-from-camera poses; returns them refined, fitness and RMSE.

    Every pose iterates until its twist is below ``converged_rad`` / ``converged_m`` or ``iterations``;
    one with fewer than 6 correspondences stays where it is (RMSE inf).
    """
    kernel = kernel or backend()
    Q = np.ascontiguousarray(Q, np.float64)
    T = np.array(T_oc, dtype=np.float64, order="C")
    H = len(T)
    fitness, rmse = np.zeros(H), np.full(H, np.inf)
    if kernel == "numba":
        _stage_compiled(Q, T, table.origin, 1.0 / table.cell_m, table.clip_hi, table.strides, table.flat_table,
                        table.points, np.ascontiguousarray(normals, np.float64),
                        np.ascontiguousarray(trust, np.float64), float(distance), float(tukey_c), int(iterations),
                        float(converged_rad), float(converged_m), fitness, rmse)
        return T, fitness, rmse
    active = np.arange(H)
    for _ in range(iterations):
        if len(active) == 0:
            break
        R = np.ascontiguousarray(T[active, :3, :3])
        eq = _numpy(Q, R, T[active, :3, 3], table, normals, trust, distance, tukey_c)
        fitness[active] = eq.matched / len(Q)
        few = eq.matched < 6
        rmse[active] = np.where(few, np.inf, np.sqrt(eq.sse / np.maximum(eq.matched, 1.0)))
        x = -np.linalg.solve(eq.A + 1e-9 * np.eye(6), eq.b[..., None])[..., 0]
        x[few] = 0.0
        T[active] = exp_se3_batch(np.asarray(x, np.float64)) @ T[active]
        moving = ~few & ((np.linalg.norm(x[:, :3], axis=1) >= converged_rad)
                         | (np.linalg.norm(x[:, 3:], axis=1) >= converged_m))
        active = active[moving]
    return T, fitness, rmse


def exp_se3_batch(x: FloatArray) -> FloatArray:
    """(H, 4, 4) of (H, 6) twists ``(omega, v)`` (rotation first, as in the ICP Jacobian)."""
    omega, v = x[:, :3], x[:, 3:]
    theta = np.linalg.norm(omega, axis=1)
    K = np.zeros((len(x), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -omega[:, 2], omega[:, 1], -omega[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = omega[:, 2], -omega[:, 1], omega[:, 0]
    small = theta < 1e-10
    th = np.where(small, 1.0, theta)
    a = np.where(small, 1.0, np.sin(th) / th)
    b = np.where(small, 0.5, (1.0 - np.cos(th)) / th ** 2)
    c = np.where(small, 1.0 / 6.0, (th - np.sin(th)) / th ** 3)
    KK = K @ K
    eye = np.eye(3)[None]
    T = np.tile(np.eye(4), (len(x), 1, 1))
    T[:, :3, :3] = eye + a[:, None, None] * K + b[:, None, None] * KK
    T[:, :3, 3] = np.einsum("hij,hj->hi", eye + b[:, None, None] * K + c[:, None, None] * KK, v)
    return T


def warm_up() -> float:
    """Load (or first compile) the compiled kernel now; returns the seconds it took.

    numba loads its on-disk cache on the first call, about a second: a node calls this at start so that
    its first registration does not pay it while frames queue.
    """
    if backend() != "numba":
        return 0.0
    from unpose_core.tracking.closest_point import ClosestPointConfig, ClosestPointTable  # noqa: PLC0415

    t0 = time.perf_counter()
    points = np.random.default_rng(0).normal(size=(64, 3)) * 0.05
    normals = points / np.linalg.norm(points, axis=1, keepdims=True)
    table = ClosestPointTable(points, 0.2, ClosestPointConfig(cells_per_diameter=8))
    icp_stage(points[:16], np.eye(4)[None], table, normals, np.ones(len(points)), 0.05, 0.02, 1, 1e-6, 1e-6)
    return time.perf_counter() - t0
