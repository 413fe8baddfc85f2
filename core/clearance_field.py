"""A map's static clearance on a grid: how far every point is from the nearest polygon or wall, at the cost
of a lookup (docs/vehicle.md, "The vehicle guard").

The clearance is 1-Lipschitz, so its value at a cell's centre, less half the cell's diagonal, bounds it
from below over the whole cell: a lookup never says a point is further from an obstacle than it is. The
field is built once per map (the map's polygons are convex, as every map file's are) and answers for any
number of points with numpy, or for one point in plain Python.
"""

from __future__ import annotations

import math

import numpy as np
from qnav.core.maps import Map

#: Grid cell (px) of the field: 2 px = 0.2 m at the world's scale, a lower bound at most 1.4 px below.
DEFAULT_CELL_PX = 2.0


def segment_polygon_clearance(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Distance (M,) from points (M, 2) to one convex polygon (V, 2); 0 inside or on its boundary."""
    a = np.asarray(polygon, dtype=np.float64)
    b = np.roll(a, -1, axis=0)
    ab = b - a
    ab2 = np.maximum(np.sum(ab * ab, axis=1), 1e-300)
    ap = points[:, None, :] - a[None, :, :]  # (M, V, 2)
    s = np.clip(np.sum(ap * ab, axis=2) / ab2, 0.0, 1.0)
    d = np.sqrt(np.sum((ap - s[..., None] * ab) ** 2, axis=2)).min(axis=1)
    cross = ab[None, :, 0] * ap[..., 1] - ab[None, :, 1] * ap[..., 0]
    inside = np.all(cross >= 0.0, axis=1) | np.all(cross <= 0.0, axis=1)
    return np.where(inside, 0.0, d)


def exact_clearance(points: np.ndarray, m: Map) -> np.ndarray:
    """Distance (M,) from points (M, 2) to the nearest polygon or wall of map ``m`` (< 0 outside it)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    wall = np.minimum(np.minimum(p[:, 0], m.width - p[:, 0]), np.minimum(p[:, 1], m.height - p[:, 1]))
    for polygon in m.polygons:
        wall = np.minimum(wall, segment_polygon_clearance(p, polygon))
    return wall


class ClearanceField:
    """The lower-bound clearance of map ``m`` on a grid of ``cell`` px (module docstring)."""

    def __init__(self, m: Map, cell: float = DEFAULT_CELL_PX):
        if not (math.isfinite(cell) and cell > 0):
            raise ValueError(f"clearance field cell must be a positive number of px, got {cell!r}")
        self.map_hash, self.cell = m.hash, float(cell)
        self.width, self.height = float(m.width), float(m.height)
        self.nx, self.ny = math.ceil(m.width / cell), math.ceil(m.height / cell)
        xs = (np.arange(self.nx) + 0.5) * cell
        ys = (np.arange(self.ny) + 0.5) * cell
        centres = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
        exact = np.concatenate([exact_clearance(chunk, m) for chunk in np.array_split(centres, 32)])
        self.values = (exact - cell * math.sqrt(0.5)).reshape(self.nx, self.ny)
        self._flat = self.values.reshape(-1).tolist()  # for at_xy: plain floats, no numpy per call

    def at(self, points: np.ndarray) -> np.ndarray:
        """Lower bounds of the clearance at points (…, 2); −1 outside the arena."""
        p = np.asarray(points, dtype=np.float64)
        x, y = p[..., 0], p[..., 1]
        ix = np.clip((x / self.cell).astype(np.int64), 0, self.nx - 1)
        iy = np.clip((y / self.cell).astype(np.int64), 0, self.ny - 1)
        inside = (x > 0.0) & (x < self.width) & (y > 0.0) & (y < self.height)
        return np.where(inside, self.values[ix, iy], -1.0)

    def at_xy(self, x: float, y: float) -> float:
        """:meth:`at` of one point."""
        if not (0.0 < x < self.width and 0.0 < y < self.height):
            return -1.0
        ix = min(int(x / self.cell), self.nx - 1)
        iy = min(int(y / self.cell), self.ny - 1)
        return self._flat[ix * self.ny + iy]
