"""PLY export of a Gaussian field for viewers and grasp planners.

Two flavours, both binary little endian:
- :func:`write_gaussian_ply`: the 3D Gaussian Splatting convention that splat viewers read
  (``x y z nx ny nz f_dc_0..2 opacity scale_0..2 rot_0..3``; colour as the degree-0 spherical-harmonic
  coefficient ``(rgb - 0.5) / C0``, opacity as a logit, scales as log radii, identity quaternions).
- :func:`write_point_cloud_ply`: centres with uint8 RGB (``x y z red green blue``), what point-cloud
  tools (Open3D, CloudCompare, PCL) and grasp planners expect.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from unpose_core.gaussians.field import GaussianField

SH_C0 = 0.28209479177387814
"""Degree-0 real spherical harmonic, ``1 / (2 sqrt(pi))``."""


def _write(path: Path | str, fields: list[tuple[str, str, np.ndarray]]) -> None:
    """Write columns ``(name, ply type, values)`` of equal length as a binary PLY vertex element."""
    n = len(fields[0][2]) if fields else 0
    np_types = {"float": "<f4", "uchar": "u1"}
    dtype = np.dtype([(name, np_types[t]) for name, t, _ in fields])
    rows = np.empty(n, dtype=dtype)
    for name, _, values in fields:
        rows[name] = values
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    header += [f"property {t} {name}" for name, t, _ in fields]
    header.append("end_header")
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(rows.tobytes())
    tmp.replace(path)


def write_gaussian_ply(field: GaussianField, path: Path | str) -> None:
    """Write every Gaussian in the 3DGS PLY convention (isotropic: three equal scales, no rotation)."""
    a = field.to_arrays()
    n = len(a)
    opac = np.clip(a.opacities.astype(np.float64), 1e-6, 1 - 1e-6)
    log_r = np.log(np.maximum(a.radii, 1e-12))
    zeros = np.zeros(n, np.float32)
    cols: list[tuple[str, str, np.ndarray]] = [("x", "float", a.means[:, 0]), ("y", "float", a.means[:, 1]),
                                               ("z", "float", a.means[:, 2]), ("nx", "float", zeros),
                                               ("ny", "float", zeros), ("nz", "float", zeros)]
    cols += [(f"f_dc_{i}", "float", (a.colors[:, i] - 0.5) / SH_C0) for i in range(3)]
    cols.append(("opacity", "float", np.log(opac / (1 - opac))))
    cols += [(f"scale_{i}", "float", log_r) for i in range(3)]
    cols += [("rot_0", "float", np.ones(n, np.float32))] + [(f"rot_{i}", "float", zeros) for i in (1, 2, 3)]
    _write(path, cols)


def write_colored_points_ply(path: Path | str, points: np.ndarray, colors: np.ndarray) -> None:
    """Write (N, 3) points with (N, 3) uint8 RGB as a binary PLY."""
    _write(path, [("x", "float", points[:, 0]), ("y", "float", points[:, 1]), ("z", "float", points[:, 2]),
                  ("red", "uchar", colors[:, 0]), ("green", "uchar", colors[:, 1]), ("blue", "uchar", colors[:, 2])])


def write_point_cloud_ply(field: GaussianField, path: Path | str, min_opacity: float = 0.5) -> int:
    """Write the centres of the Gaussians at least ``min_opacity`` opaque with RGB; returns the count."""
    points, colors = field.point_cloud(min_opacity)
    write_colored_points_ply(path, points, colors)
    return len(points)
