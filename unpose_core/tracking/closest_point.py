"""Closest model point by table lookup: a voxel grid around the model that stores, per cell, its nearest point.

ICP asks "which model point is nearest to this observed point?" for every point of every iteration,
and registration asks it for hundreds of hypotheses at once. A KD-tree answers in O(log n) per query
with Python-visible overhead per call; a lookup table answers a whole (H, N, 3) batch with one
quantisation and one gather. The table is built once per model version from the Euclidean distance
transform of the occupied cells (scipy's exact EDT returns the nearest occupied cell of every cell),
so building it costs milliseconds, not a query per cell.

The answer is the point stored in the nearest occupied *cell*: within about one cell (``cell_m``) of
the true nearest point. ICP uses it point-to-plane, where sliding along a smooth surface barely
changes the residual, and the cell is at most the model's own point spacing by default.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy import ndimage

if TYPE_CHECKING:
    import numpy.typing as npt

    from unpose_core.interfaces import FloatArray



@dataclass(frozen=True)
class ClosestPointConfig:
    """Resolution and reach of the table."""

    cells_per_diameter: int = 96
    """Cell side = the model's diameter / this (the model is thinned to about 1/60 of its extent)."""
    reach_fraction: float = 0.2
    """The table covers the model's box grown by this fraction of the diameter on every side; points
    farther out have no correspondence (every ICP stage's distance is below it)."""
    max_cells: int = 4_000_000
    """Cap on the table's size (the cell grows to respect it): 16 MB of indices."""


class ClosestPointTable:
    """Nearest model point of any query point, by lookup."""

    def __init__(self, points: FloatArray, diameter: float, cfg: ClosestPointConfig | None = None) -> None:
        """Rasterise ``points`` (object frame) and take the distance transform of the occupied cells."""
        self.cfg = cfg or ClosestPointConfig()
        self.points = np.ascontiguousarray(points, dtype=np.float64)
        if len(self.points) == 0:
            msg = "a closest-point table needs at least one model point"
            raise ValueError(msg)
        diameter = max(float(diameter), 1e-3)
        reach = self.cfg.reach_fraction * diameter
        lo = self.points.min(axis=0) - reach
        hi = self.points.max(axis=0) + reach
        cell = diameter / self.cfg.cells_per_diameter
        while np.prod(np.ceil((hi - lo) / cell)) > self.cfg.max_cells:
            cell *= 1.25
        self.cell_m = float(cell)
        self.origin = lo
        self.shape = tuple(int(n) for n in np.ceil((hi - lo) / cell).astype(int) + 1)
        ijk = self._cells(self.points)
        occupied_index = np.full(self.shape, -1, np.int64)
        occupied_index[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = np.arange(len(self.points))
        # EDT of the empty cells gives, for every cell, the index of the nearest occupied cell.
        nearest = ndimage.distance_transform_edt(occupied_index < 0, return_distances=False, return_indices=True)
        table = occupied_index[nearest[0], nearest[1], nearest[2]]
        # One layer of "no point" around it: a query outside is clipped onto that layer, no test needed.
        # int16 while the model is small (the default thinning keeps <= 6000 points): half the cache footprint,
        # and the lookups are random accesses, so the table's size is what the time depends on.
        dtype = np.int16 if len(self.points) < np.iinfo(np.int16).max else np.int32
        self.flat_table = np.pad(table, 1, constant_values=-1).ravel().astype(dtype)
        padded = np.asarray(self.shape) + 2
        self.strides = np.array([padded[1] * padded[2], padded[2], 1], np.int64)
        self.clip_hi = (padded - 1).astype(np.float64)
        # Query points carry a sentinel row for "no point" (index -1): far away, so its distance is inf.
        self._points_ext = np.vstack([self.points, np.full((1, 3), 1e9)])

    def _cells(self, q: FloatArray) -> npt.NDArray[np.int64]:
        cells: npt.NDArray[np.int64] = np.floor((q - self.origin) / self.cell_m).astype(np.int64)
        return cells

    def query(self, q: FloatArray, max_distance: float | FloatArray = np.inf,
              ) -> tuple[FloatArray, npt.NDArray[np.int64]]:
        """Distances and indices of the nearest model points of ``q`` (..., 3), object frame.

        Outside the table, or farther than ``max_distance`` (a scalar, or one per leading batch
        entry), the distance is ``inf`` and the index ``-1``.
        """
        q = np.asarray(q, dtype=np.float64)
        cells = (q - self.origin) * (1.0 / self.cell_m) + 1.0  # +1: the padding layer
        np.clip(cells, 0.0, self.clip_hi, out=cells)
        flat = np.floor(cells, out=cells) @ self.strides.astype(np.float64)
        j = self.flat_table[flat.astype(np.int64)]
        diff = q - self._points_ext[j]
        d = np.sqrt((diff * diff).sum(axis=-1))
        limit = np.asarray(max_distance, dtype=np.float64)
        if limit.ndim:
            limit = limit.reshape(limit.shape + (1,) * (d.ndim - limit.ndim))
        far = d > limit
        d[far] = np.inf
        j = j.astype(np.int64)
        j[far] = -1
        return d, j
