"""Clearance from the static obstacles: exact distances to polygons and walls, and :class:`ClearanceGrid`,
the cached "is this point at least ``margin`` from everything static?" that episode sampling asks millions
of times."""

from __future__ import annotations

import numpy as np
from qnav.sim.geometry import PolygonSet


def point_polygon_distance(points: np.ndarray, polys: PolygonSet) -> np.ndarray:
    """Euclidean distance (M, P) from points (M, 2) to each polygon; 0 inside or on the boundary."""
    x = np.asarray(points, dtype=np.float64)
    if polys.n_polygons == 0:
        return np.full((*x.shape[:-1], 0), np.inf)
    if x.ndim == 2:
        return _point_polygon_distance_flat(x, polys)
    a, b = polys.starts, polys.ends
    ab = b - a
    ab2 = np.sum(ab * ab, axis=-1)
    ax = x[..., None, None, :] - a  # (M, P, F, 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.clip(np.sum(ax * ab, axis=-1) / ab2, 0.0, 1.0)
    s = np.where(ab2 > 0, s, 0.0)
    nearest = a + s[..., None] * ab
    dist = np.sqrt(np.sum((x[..., None, None, :] - nearest) ** 2, axis=-1)).min(axis=-1)
    inside = (np.einsum("...k,pfk->...pf", x, polys.normals) <= polys.offsets).all(axis=-1)
    return np.where(inside, 0.0, dist)


def _point_polygon_distance_flat(x: np.ndarray, polys: PolygonSet) -> np.ndarray:
    """:func:`point_polygon_distance` for (M, 2) points on (M, P·F) arrays: the same arithmetic, fewer
    and smaller temporaries."""
    n_poly, n_faces = polys.offsets.shape
    a = polys.starts.reshape(-1, 2)
    b = polys.ends.reshape(-1, 2)
    ax_, ay_ = a[:, 0], a[:, 1]
    abx, aby = b[:, 0] - ax_, b[:, 1] - ay_
    ab2 = abx * abx + aby * aby
    px, py = x[:, 0:1], x[:, 1:2]
    dx, dy = px - ax_, py - ay_
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (dx * abx + dy * aby) / ab2
    s = np.minimum(np.maximum(s, 0.0), 1.0)
    s = np.where(ab2 > 0, s, 0.0)
    ex = px - (ax_ + s * abx)
    ey = py - (ay_ + s * aby)
    dist = np.sqrt(ex * ex + ey * ey).reshape(-1, n_poly, n_faces).min(axis=-1)
    nrm = polys.normals.reshape(-1, 2)
    inside = (nrm[:, 0] * px + nrm[:, 1] * py <= polys.offsets.reshape(-1)).reshape(-1, n_poly, n_faces)
    return np.where(inside.all(axis=-1), 0.0, dist)


def point_wall_clearance(points: np.ndarray, width: float, height: float) -> np.ndarray:
    """Distance from points (…, 2) to the nearest wall; negative outside the arena."""
    x = np.asarray(points, dtype=np.float64)
    return np.minimum(np.minimum(x[..., 0], width - x[..., 0]), np.minimum(x[..., 1], height - x[..., 1]))


def static_clearance(points: np.ndarray, polys: PolygonSet, width: float, height: float) -> np.ndarray:
    """Distance from points (…, 2) to the nearest polygon or wall (0 inside a polygon, < 0 outside)."""
    wall = point_wall_clearance(points, width, height)
    if polys.n_polygons == 0:
        return wall
    return np.minimum(wall, point_polygon_distance(points, polys).min(axis=-1))


#: From this many points on, :meth:`ClearanceGrid.clear_exact` culls (point, polygon) pairs first (fewer
#: elements, more numpy calls: a gain only for large batches).
_CULL_POINTS = 256


class ClearanceGrid:
    """Exact "is this point at least ``margin`` from every polygon and wall?" at the cost of a lookup.

    The static clearance is 1-Lipschitz, so its value at a cell's centre bounds it over the whole cell
    (± half the cell diagonal). Points in cells that are surely clear or surely blocked are answered from
    the grid; only points in cells straddling the ``margin`` level set get the exact computation.
    """

    #: :meth:`classify` answers: surely closer than the margin, surely clear, or needs the exact check.
    BLOCKED, CLEAR, UNSURE = 0, 1, 2

    def __init__(self, polys: PolygonSet, width: float, height: float, cell: float = 2.0):
        self.polys, self.width, self.height, self.cell = polys, float(width), float(height), float(cell)
        self.nx, self.ny = int(np.ceil(width / cell)), int(np.ceil(height / cell))
        xs = (np.arange(self.nx) + 0.5) * cell
        ys = (np.arange(self.ny) + 0.5) * cell
        centres = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
        values = np.concatenate(
            [static_clearance(chunk, polys, width, height) for chunk in np.array_split(centres, 16)]
        )
        self.values = values.reshape(self.nx, self.ny)
        self.half_diag = cell * np.sqrt(0.5)
        self._tables: dict[float, np.ndarray] = {}
        self._cell_lists: dict[float, np.ndarray] = {}
        # The exact test's edges and faces, flat (P·F,), for clear_exact.
        a, ab = polys.starts.reshape(-1, 2), (polys.ends - polys.starts).reshape(-1, 2)
        ab2 = np.sum(ab * ab, axis=1)
        self._ax, self._ay = a[:, 0].copy(), a[:, 1].copy()
        self._abx, self._aby = ab[:, 0].copy(), ab[:, 1].copy()
        with np.errstate(divide="ignore"):
            self._inv_ab2 = np.where(ab2 > 0, 1.0 / ab2, 0.0)  # padding edges: the vertex itself
        self._fnx, self._fny = polys.normals[:, :, 0].reshape(-1), polys.normals[:, :, 1].reshape(-1)
        self._foff = polys.offsets.reshape(-1)
        self._edges_by_polygon = tuple(
            v.reshape(polys.offsets.shape) for v in (self._ax, self._ay, self._abx, self._aby, self._inv_ab2)
        )
        # Table statuses are exact for sampled points only if no cell pokes out of the arena.
        self._exact_cover = self.nx * self.cell == self.width and self.ny * self.cell == self.height

    def _table(self, margin: float) -> np.ndarray:
        """Per-cell :meth:`classify` answers for one margin (flat, int8), built on first use."""
        table = self._tables.get(margin)
        if table is None:
            c = self.values.reshape(-1)
            table = np.where(c >= margin - self.half_diag, self.UNSURE, self.BLOCKED).astype(np.int8)
            table[c >= margin + self.half_diag] = self.CLEAR
            self._tables[margin] = table
        return table

    def classify(self, points: np.ndarray, margin: float) -> np.ndarray:
        """Per point (M, 2): :attr:`CLEAR`, :attr:`BLOCKED` or :attr:`UNSURE` (int8) for ``margin``.

        Points on or outside the arena boundary are BLOCKED. Resolve UNSURE ones with
        :meth:`clear_exact`; :meth:`clear` does both.
        """
        x = np.asarray(points, dtype=np.float64)
        px, py = x[:, 0], x[:, 1]
        inside = (px > 0) & (px < self.width) & (py > 0) & (py < self.height)
        ix = np.minimum(np.maximum((px / self.cell).astype(np.int64), 0), self.nx - 1)
        iy = np.minimum(np.maximum((py / self.cell).astype(np.int64), 0), self.ny - 1)
        ix *= self.ny
        ix += iy
        status = self._table(float(margin))[ix]
        status[~inside] = self.BLOCKED
        return status

    def _cells(self, margin: float) -> np.ndarray:
        """Flat indices of the cells that can hold points clear by ``margin`` (not BLOCKED)."""
        cells = self._cell_lists.get(margin)
        if cells is None:
            cells = np.flatnonzero(self._table(float(margin)) != self.BLOCKED)
            self._cell_lists[margin] = cells
        return cells

    def sample(self, u: np.ndarray, margin: float) -> np.ndarray:
        """Candidate points (M, 2) from uniforms u (M, 2) in [0, 1): uniform over the cells that are not
        BLOCKED for ``margin``.

        Every point clear by ``margin`` lies in such a cell and the cells have equal areas, so keeping the
        candidates that pass the exact test gives points uniform over the free space, like rejection
        sampling over the whole arena, with far fewer rejections. ``u[:, 0]`` picks the cell and, by its
        fractional part, the x offset in it; ``u[:, 1]`` the y offset. Without any such cell every point
        lies outside the arena (so it is BLOCKED).
        """
        cells = self._cells(margin)
        if cells.size == 0:
            return np.full((len(u), 2), -1.0)
        v = u[:, 0] * cells.size
        k = np.minimum(v.astype(np.int64), cells.size - 1)
        frac = v - k
        ix, iy = np.divmod(cells[k], self.ny)
        out = np.empty((len(u), 2))
        out[:, 0] = (ix + frac) * self.cell
        out[:, 1] = (iy + u[:, 1]) * self.cell
        return out

    def sample_classified(self, u: np.ndarray, margin: float) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`sample` and the points' :meth:`classify` status (int8), read off their cells."""
        pts = self.sample(u, margin)
        if not (self._exact_cover and margin > self.half_diag) or len(self._cells(margin)) == 0:
            return pts, self.classify(pts, margin)
        # A cell touching the arena boundary has its centre within half a cell of a wall, so it can be
        # CLEAR only for margins below half a cell diagonal: here every CLEAR cell is interior and
        # the sampled points' cells carry their exact status (UNSURE ones get the exact test).
        cells = self._cells(margin)
        k = np.minimum((u[:, 0] * cells.size).astype(np.int64), cells.size - 1)
        return pts, self._table(float(margin)).take(cells.take(k))

    def clear_exact(self, points: np.ndarray, margin: float) -> np.ndarray:
        """The exact answer for any points (M, 2): at least ``margin`` from every polygon and wall.

        Same as ``static_clearance(points) >= margin`` (up to rounding at the margin itself), with
        squared edge distances and no per-polygon reductions: cheap for the few points it gets.
        """
        x = np.asarray(points, dtype=np.float64)
        px, py = x[:, 0:1], x[:, 1:2]
        wall = np.minimum(np.minimum(px, self.width - px), np.minimum(py, self.height - py))
        ok = wall[:, 0] >= margin
        if self.polys.n_polygons == 0 or len(x) == 0 or margin <= 0:
            return ok  # polygon distances are ≥ 0: only walls can fail a margin ≤ 0
        if len(x) >= _CULL_POINTS:
            return self._clear_exact_culled(x, px, py, ok, margin)
        dx, dy = px - self._ax, py - self._ay
        s = (dx * self._abx + dy * self._aby) * self._inv_ab2
        np.maximum(s, 0.0, out=s)
        np.minimum(s, 1.0, out=s)
        ex = dx - s * self._abx
        ey = dy - s * self._aby
        close = (ex * ex + ey * ey < margin * margin).any(axis=1)
        inside = self._fnx * px + self._fny * py <= self._foff
        inside = inside.reshape(len(x), *self.polys.offsets.shape).all(axis=2).any(axis=1)
        return ok & ~close & ~inside

    def _clear_exact_culled(
        self, x: np.ndarray, px: np.ndarray, py: np.ndarray, ok: np.ndarray, margin: float
    ) -> np.ndarray:
        """:meth:`clear_exact` for many points: edge distances only for (point, polygon) pairs that a face
        does not already separate by more than the margin (a convex polygon is at least as far as any of
        its face lines), so a point near one polygon is tested against its edges only. The same
        expressions on the remaining pairs, so the same answers; the slack keeps pairs whose face
        distance is within rounding of the margin."""
        n_poly, n_faces = self.polys.offsets.shape
        side = self._fnx * px
        side += self._fny * py
        side -= self._foff  # sign of n·x − c: the sign of the comparison n·x ≤ c
        per_face = side.reshape(len(x), n_poly, n_faces)
        worst = per_face[:, :, 0].copy()
        for f in range(1, n_faces):
            np.maximum(worst, per_face[:, :, f], out=worst)
        ok &= (worst > 0).all(axis=1)  # inside a polygon: every face's n·x ≤ c
        near = worst < margin + 1e-6 * (1.0 + margin)
        near &= ok[:, None]
        i, p = np.nonzero(near)
        if i.size:
            ax, ay, abx, aby, inv = self._edges_by_polygon
            abx, aby = abx.take(p, axis=0), aby.take(p, axis=0)
            dx = x[:, 0].take(i)[:, None] - ax.take(p, axis=0)
            dy = x[:, 1].take(i)[:, None] - ay.take(p, axis=0)
            s = (dx * abx + dy * aby) * inv.take(p, axis=0)
            np.maximum(s, 0.0, out=s)
            np.minimum(s, 1.0, out=s)
            ex = dx - s * abx
            ey = dy - s * aby
            ok[i[(ex * ex + ey * ey < margin * margin).any(axis=1)]] = False
        return ok

    def clear(self, points: np.ndarray, margin: float) -> np.ndarray:
        x = np.asarray(points, dtype=np.float64)
        status = self.classify(x, margin)
        ok = status == self.CLEAR
        unsure = status == self.UNSURE
        if unsure.any():
            ok[unsure] = self.clear_exact(x[unsure], margin)
        return ok
