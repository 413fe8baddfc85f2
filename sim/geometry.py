"""Exact 2-D geometry, vectorised with numpy: the one module shared by the world, sim, runtime and planners.

Obstacles are convex polygons (as half-planes ``n·x ≤ c``), discs and the arena walls. Every query takes
arrays of points or segments and answers for all of them in one call. Contact is *closed*: touching an
edge, a vertex or a disc's boundary counts as a hit.

Rays and segments against polygons use one Cyrus–Beck clip: a segment ``p + t·d, t ∈ [0, t_max]``
meets a convex polygon iff the interval of ``t`` satisfying every face's inequality is non-empty; its
lower end is the first contact (0 when ``p`` is inside).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from qnav.core.maps import Map

#: Absolute slack (px) in the clip interval test, so that an exact vertex or edge graze counts as contact
#: despite rounding.
CONTACT_TOL = 1e-9
#: Extra distance (px) a polygon or disc is kept in a query by the bounding-circle culls: far more than any
#: rounding, so culling never changes an answer.
_CULL_SLACK = 1.0


@dataclass(frozen=True)
class PolygonSet:
    """All polygons of a map, padded to a common face count F.

    normals (P, F, 2), offsets (P, F): face f of polygon p is ``normals[p, f]·x ≤ offsets[p, f]``; padding
    faces are ``0·x ≤ 1`` (always true). starts/ends (P, F, 2): the edge segments (padding edges are a
    repeated vertex, i.e. zero length).
    """

    normals: np.ndarray
    offsets: np.ndarray
    starts: np.ndarray
    ends: np.ndarray

    @property
    def n_polygons(self) -> int:
        return self.normals.shape[0]

    @classmethod
    def from_vertices(cls, polygons: list[np.ndarray] | tuple[np.ndarray, ...]) -> PolygonSet:
        n_faces = max((len(p) for p in polygons), default=1)
        n = len(polygons)
        normals = np.zeros((n, n_faces, 2))
        offsets = np.ones((n, n_faces))
        starts = np.zeros((n, n_faces, 2))
        ends = np.zeros((n, n_faces, 2))
        for i, v in enumerate(polygons):
            v = np.asarray(v, dtype=np.float64)
            e = np.roll(v, -1, axis=0) - v
            area2 = np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1])
            # Outward normal: (e_y, −e_x) for positive shoelace area, the opposite otherwise.
            nrm = np.stack([e[:, 1], -e[:, 0]], axis=1) * (1.0 if area2 > 0 else -1.0)
            nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
            k = len(v)
            normals[i, :k] = nrm
            offsets[i, :k] = np.sum(nrm * v, axis=1)
            starts[i, :k] = v
            ends[i, :k] = np.roll(v, -1, axis=0)
            starts[i, k:] = v[-1]
            ends[i, k:] = v[-1]
        return cls(normals, offsets, starts, ends)

    @classmethod
    def from_map(cls, world_map: Map) -> PolygonSet:
        return cls.from_vertices(world_map.polygons)

    @functools.cached_property
    def face_counts(self) -> tuple[int, ...]:
        """Number of real (non-padding) faces of each polygon; padding faces come last."""
        return tuple(int(np.count_nonzero(np.any(n != 0, axis=1))) for n in self.normals)

    @functools.cached_property
    def bounding_circles(self) -> tuple[np.ndarray, np.ndarray]:
        """Centres (P, 2) and radii (P,) of circles containing each polygon (for culling far queries)."""
        centres = 0.5 * (self.starts.min(axis=1) + self.starts.max(axis=1))
        radii = np.linalg.norm(self.starts - centres[:, None, :], axis=-1).max(axis=1)
        return centres, radii

    @functools.cached_property
    def scalar_rows(self) -> tuple[tuple[float, float, float, tuple[tuple[float, float, float], ...]], ...]:
        """Per polygon, as Python floats: its bounding-circle centre x, y, radius + cull slack, and its
        faces (n_x, n_y, c), padding included (for :func:`segment_polygon_contact_one`)."""
        centres, radii = self.bounding_circles
        rows = []
        for p in range(self.n_polygons):
            faces = tuple(
                (float(self.normals[p, f, 0]), float(self.normals[p, f, 1]), float(self.offsets[p, f]))
                for f in range(self.normals.shape[1])
            )
            rows.append((float(centres[p, 0]), float(centres[p, 1]), float(radii[p] + _CULL_SLACK), faces))
        return tuple(rows)


def _clip(num: np.ndarray, den: np.ndarray, t_max: float) -> np.ndarray:
    """First contact ``t`` per polygon for constraints ``den·t ≤ num`` over faces (last axis); inf if none.

    The reduction over the (short) face axis is a Python loop of elementwise ops: numpy reduces a short
    innermost axis slowly.
    """
    shape = np.broadcast_shapes(num.shape, den.shape)[:-1]
    t_lo = np.zeros(shape)
    t_hi = np.full(shape, float(t_max))
    blocked = np.zeros(shape, dtype=bool)
    with np.errstate(divide="ignore", invalid="ignore"):
        for f in range(num.shape[-1]):
            nf, df = num[..., f], den[..., f]
            t = nf / df
            np.maximum(t_lo, np.where(df < 0, t, 0.0), out=t_lo)
            np.minimum(t_hi, np.where(df > 0, t, np.inf), out=t_hi)
            blocked |= (df == 0) & (nf < 0)
    hit = (t_lo <= t_hi + CONTACT_TOL) & ~blocked
    return np.where(hit, t_lo, np.inf)


def segment_polygon_contact(
    p0: np.ndarray, p1: np.ndarray, polys: PolygonSet
) -> tuple[np.ndarray, np.ndarray]:
    """First contact of segments p0→p1 (…, 2) with any polygon.

    Returns ``(t, index)``: t ∈ [0, 1] the fraction of the segment at first contact (inf when the segment
    is free) and the polygon index (−1 when free).
    """
    p0 = np.asarray(p0, dtype=np.float64)
    d = np.asarray(p1, dtype=np.float64) - p0
    if polys.n_polygons == 0:
        shape = np.broadcast_shapes(p0.shape, d.shape)[:-1]
        return np.full(shape, np.inf), np.full(shape, -1)
    if p0.ndim == 2 and d.shape == p0.shape:
        return _segment_polygon_contact_culled(p0, d, polys)
    num = polys.offsets - np.einsum("...k,pfk->...pf", p0, polys.normals)
    den = np.einsum("...k,pfk->...pf", d, polys.normals)
    t = _clip(num, den, 1.0)
    idx = np.argmin(t, axis=-1)
    t_min = np.take_along_axis(t, idx[..., None], axis=-1)[..., 0]
    return t_min, np.where(np.isfinite(t_min), idx, -1)


def _segment_polygon_contact_culled(
    p0: np.ndarray, d: np.ndarray, polys: PolygonSet
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`segment_polygon_contact` for (M, 2) segments: the same clip, run at once over all faces for
    just the (segment, polygon) pairs that reach the polygon's bounding circle (a step rarely comes near
    more than one polygon). Padding faces (0·x ≤ 1) neither bound nor block, as in the dense clip."""
    m = len(p0)
    n_poly = polys.n_polygons
    px, py, dx, dy = p0[:, 0], p0[:, 1], d[:, 0], d[:, 1]
    centres, radii = polys.bounding_circles
    ox = px - centres[:, 0:1]
    oy = py - centres[:, 1:2]  # (P, M)
    reach = np.sqrt(dx * dx + dy * dy) + (radii + _CULL_SLACK)[:, None]
    pairs = np.flatnonzero(ox * ox + oy * oy <= reach * reach)
    t_all = np.full(n_poly * m, np.inf)
    if pairs.size:
        poly, seg = np.divmod(pairs, m)
        nx = np.take(polys.normals[:, :, 0].T, poly, axis=1)  # (F, Q)
        ny = np.take(polys.normals[:, :, 1].T, poly, axis=1)
        qx, qy, ex, ey = px.take(seg), py.take(seg), dx.take(seg), dy.take(seg)
        num = np.take(polys.offsets.T, poly, axis=1) - (nx * qx + ny * qy)
        den = nx * ex + ny * ey
        with np.errstate(divide="ignore", invalid="ignore"):
            t = num / den
        t_lo = np.where(den < 0, t, 0.0).max(axis=0)
        np.maximum(t_lo, 0.0, out=t_lo)
        t_hi = np.where(den > 0, t, np.inf).min(axis=0)
        np.minimum(t_hi, 1.0, out=t_hi)
        blocked = ((den == 0) & (num < 0)).any(axis=0)
        hit = (t_lo <= t_hi + CONTACT_TOL) & ~blocked
        t_all[pairs] = np.where(hit, t_lo, np.inf)
    t_all = t_all.reshape(n_poly, m)
    idx = t_all.argmin(axis=0)
    t_min = t_all.min(axis=0)
    return t_min, np.where(np.isfinite(t_min), idx, -1)


def moving_disc_contact(
    p0: np.ndarray, p1: np.ndarray, c0: np.ndarray, c1: np.ndarray, radius: float
) -> tuple[np.ndarray, np.ndarray]:
    """First contact of a point moving p0→p1 (N, 2) with discs moving c0→c1 (N, K, 2), both linearly.

    Exact continuous check in the relative frame: the first ``t ∈ [0, 1]`` with ``|r0 + t·v| ≤ radius``.
    Returns ``(t, index)`` like :func:`segment_polygon_contact`. Static discs: pass ``c1 = c0``. The
    disc arrays broadcast against the points (e.g. (K, 2) discs shared by all N points).
    """
    p0 = np.asarray(p0, dtype=np.float64)
    p1 = np.asarray(p1, dtype=np.float64)
    c0 = np.asarray(c0, dtype=np.float64)
    c1 = np.asarray(c1, dtype=np.float64)
    shape = np.broadcast_shapes(p0.shape[:-1], p1.shape[:-1], c0.shape[:-2], c1.shape[:-2])
    px, py = p0[..., 0], p0[..., 1]
    dpx, dpy = p1[..., 0] - px, p1[..., 1] - py
    r2 = radius * radius
    batch = (*shape, 2)
    if p0.ndim == 2 and c0.ndim == 3 and c0.shape[-2] > 0 and p0.shape == p1.shape == batch and (
        c0.shape == c1.shape == (*shape, *c0.shape[-2:])
    ):
        # (N, K) batch: all discs at once on (K, N) arrays (long inner axis), the same arithmetic.
        cx, cy = c0[:, :, 0].T, c0[:, :, 1].T
        rx, ry = px - cx, py - cy
        vx = dpx - (c1[:, :, 0].T - cx)
        vy = dpy - (c1[:, :, 1].T - cy)
        a = vx * vx + vy * vy
        b = rx * vx + ry * vy
        cc = (rx * rx + ry * ry) - r2
        disc = b * b - a * cc
        with np.errstate(divide="ignore", invalid="ignore"):
            t_enter = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
        hit_later = (cc > 0) & (a > 0) & (disc >= 0) & (t_enter >= 0) & (t_enter <= 1.0)
        t = np.where(cc <= 0, 0.0, np.where(hit_later, t_enter, np.inf))
        idx = t.argmin(axis=0)
        t_min = t.min(axis=0)
        return t_min, np.where(np.isfinite(t_min), idx, -1)
    t_min = np.full(shape, np.inf)
    idx = np.full(shape, -1)
    # One disc at a time on (N,) arrays: the same arithmetic as on (N, K, 2), without short-axis reductions.
    with np.errstate(divide="ignore", invalid="ignore"):
        for k in range(c0.shape[-2]):
            cx, cy = c0[..., k, 0], c0[..., k, 1]
            rx, ry = px - cx, py - cy
            vx = dpx - (c1[..., k, 0] - cx)
            vy = dpy - (c1[..., k, 1] - cy)
            a = vx * vx + vy * vy
            b = rx * vx + ry * vy
            cc = (rx * rx + ry * ry) - r2
            disc = b * b - a * cc
            t_enter = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
            hit_later = (cc > 0) & (a > 0) & (disc >= 0) & (t_enter >= 0) & (t_enter <= 1.0)
            t = np.where(cc <= 0, 0.0, np.where(hit_later, t_enter, np.inf))
            better = t < t_min
            t_min = np.where(better, t, t_min)
            idx = np.where(better, k, idx)
    return t_min, idx


def segment_wall_contact(p0: np.ndarray, p1: np.ndarray, width: float, height: float) -> np.ndarray:
    """First ``t ∈ [0, 1]`` at which segments p0→p1 (…, 2), starting inside the arena, touch a wall."""
    p0 = np.asarray(p0, dtype=np.float64)
    d = np.asarray(p1, dtype=np.float64) - p0
    size = np.array([width, height])
    with np.errstate(divide="ignore", invalid="ignore"):
        t_low = np.where(d < 0, -p0 / d, np.inf)
        t_high = np.where(d > 0, (size - p0) / d, np.inf)
    t = np.minimum(t_low, t_high).min(axis=-1)
    outside = ((p0 <= 0) | (p0 >= size)).any(axis=-1)
    t = np.where(outside, 0.0, t)
    return np.where(t <= 1.0, t, np.inf)


def segments_hit_static(
    p0: np.ndarray,
    p1: np.ndarray,
    polys: PolygonSet,
    width: float,
    height: float,
    discs: np.ndarray | None = None,
    radius: float = 0.0,
) -> np.ndarray:
    """True where segment p0→p1 (M, 2) touches a polygon, a static disc (K, 2) or a wall."""
    p0 = np.asarray(p0, dtype=np.float64)
    p1 = np.asarray(p1, dtype=np.float64)
    hit = np.isfinite(segment_polygon_contact(p0, p1, polys)[0])
    hit |= np.isfinite(segment_wall_contact(p0, p1, width, height))
    if discs is not None and len(discs):
        c = np.broadcast_to(np.asarray(discs, dtype=np.float64), (*p0.shape[:-1], *np.shape(discs)))
        hit |= np.isfinite(moving_disc_contact(p0, p1, c, c, radius)[0])
    return hit


class RayCaster:
    """Exact ray casting for a fixed set of unit directions (the 8 range sensors) on one map.

    The per-direction terms (``n·u`` for every face, wall reciprocals) are computed once. A cast runs a
    fixed, small number of numpy operations whatever the batch size: polygons and discs are culled to
    the (origin, obstacle) pairs within reach, and polygon faces are clipped for the (ray, pair)
    triples whose ray can meet the polygon's bounding circle, all at once.
    """

    def __init__(
        self,
        polys: PolygonSet,
        width: float,
        height: float,
        directions: np.ndarray,
        d_max: float,
        dtype: type = np.float64,
    ):
        self.polys = polys
        self.dtype = dtype
        self.width = float(width)
        self.height = float(height)
        self.directions = np.asarray(directions, dtype=np.float64)
        self.d_max = float(d_max)
        n_rays = len(self.directions)
        den = np.einsum("rk,pfk->pfr", self.directions, polys.normals)  # (P, F, R)
        with np.errstate(divide="ignore"):
            inv = 1.0 / den
        # Along a ray, face f of a polygon bounds t from below when n·u < 0 (entering), from above when
        # n·u > 0 (exiting); a face parallel to the ray (n·u = 0) blocks it when the origin is outside it.
        # Padding faces (0·x ≤ 1) have n·u = 0 and room 1 > 0: they never bound or block anything.
        # Stored face-major, (F, P·R) with column p·R + r, for gathering per (polygon, ray).
        def face_major(a: np.ndarray) -> np.ndarray:
            return np.ascontiguousarray(a.transpose(1, 0, 2).reshape(a.shape[1], -1))

        self._inv_in = face_major(np.where(den < 0, inv, 0.0)).astype(self.dtype)
        self._inv_out = face_major(np.where(den > 0, inv, 0.0)).astype(self.dtype)
        self._off_out = face_major(np.where(den > 0, 0.0, np.inf)).astype(self.dtype)
        self._parallel = face_major(den == 0)
        # Face planes, (F, P).
        self._nx = np.ascontiguousarray(polys.normals[:, :, 0].T)
        self._ny = np.ascontiguousarray(polys.normals[:, :, 1].T)
        self._off = np.ascontiguousarray(polys.offsets.T)
        centres, radii = polys.bounding_circles
        self._cx, self._cy = centres[:, 0].copy(), centres[:, 1].copy()
        self._circle2 = (radii + _CULL_SLACK) ** 2
        self._reach2 = (radii + self.d_max + _CULL_SLACK) ** 2
        self._n_rays = n_rays
        u = self.directions
        with np.errstate(divide="ignore"):
            self._wall_inv = np.where(u != 0, 1.0 / u, np.inf)
        self._wall_ahead = np.where(u > 0, 1.0, 0.0) * np.array([self.width, self.height])
        # Rays that meet the walls of axis k (u_k ≠ 0).
        self._wall_rays = [np.flatnonzero(np.isfinite(self._wall_inv[:, k])) for k in range(2)]
        # Per axis k: (rays that can meet a wall of that axis, their wall coordinate, 1/direction), columns.
        self._wall_cols = [
            (rays, self._wall_ahead[rays, k][:, None], self._wall_inv[rays, k][:, None])
            for k, rays in enumerate(self._wall_rays)
        ]

    def cast(self, origins: np.ndarray, discs: np.ndarray | None = None, radius: float = 0.0) -> np.ndarray:
        """Distances (N, R) from origins (N, 2) along each direction to the first obstacle, capped at d_max.

        discs: (N, K, 2) disc centres per origin (or None). An origin inside an obstacle reads 0.
        Internally arrays are (R, N): numpy's inner loops then run over the long batch axis. One float64
        origin is cast by :meth:`cast_one` (the same numbers, without numpy's per-call overhead).
        """
        p = np.asarray(origins, dtype=np.float64)
        if p.shape == (1, 2) and self.dtype is np.float64:
            c = None if discs is None else np.asarray(discs, dtype=np.float64)
            if c is None or (c.ndim == 3 and c.shape[0] == 1 and c.shape[2] == 2):
                centres = [] if c is None else c[0].tolist()
                return np.array([self.cast_one(float(p[0, 0]), float(p[0, 1]), centres, radius)])
        return self.cast_batch(p, discs, radius)

    @functools.cached_property
    def _one_tables(self) -> tuple[list[tuple[float, float, float, float]], list[tuple]]:
        """Python-float tables for :meth:`cast_one`. Per ray: (u_x, u_y, wall term x, wall term y), the
        wall terms ``(ahead, 1/u)`` of t = (ahead − p)·(1/u) per axis, None where 1/u is not finite. Per polygon: its
        bounding circle (x, y, reach², circle²), face planes (n_x, n_y, c) and per ray the entering faces
        (f, 1/n·u), the exiting faces (f, 1/n·u) and the parallel faces (f,)."""
        rays = []
        for r, (ux, uy) in enumerate(self.directions.tolist()):
            walls = tuple(
                (float(self._wall_ahead[r, k]), float(self._wall_inv[r, k]))
                if np.isfinite(self._wall_inv[r, k])
                else None
                for k in range(2)
            )
            rays.append((ux, uy, *walls))
        polys = []
        n_faces = self._nx.shape[0]
        for p in range(self.polys.n_polygons):
            planes = [(float(self._nx[f, p]), float(self._ny[f, p]), float(self._off[f, p])) for f in range(n_faces)]
            per_ray = []
            for r in range(self._n_rays):
                col = p * self._n_rays + r
                entering = tuple((f, float(self._inv_in[f, col])) for f in range(n_faces) if self._inv_in[f, col] != 0)
                exiting = tuple((f, float(self._inv_out[f, col])) for f in range(n_faces) if self._inv_out[f, col] != 0)
                parallel = tuple(f for f in range(n_faces) if self._parallel[f, col])
                per_ray.append((entering, exiting, parallel))
            circle = (float(self._cx[p]), float(self._cy[p]), float(self._reach2[p]), float(self._circle2[p]))
            polys.append((*circle, planes, per_ray))
        return rays, polys

    def cast_one(self, px: float, py: float, discs: list, radius: float = 0.0) -> list[float]:
        """:meth:`cast_batch` of the one origin (px, py) with disc centres ``discs`` [(x, y), …], in Python
        floats, equal bit for bit.

        Walls and discs repeat the vectorised operations in order. For polygons the clip's result is
        ``max(0, max_f lo_f)`` and ``min(d_max, min_f hi_f)``, whose values do not depend on the order and
        (after the clamp at +0) carry no zero sign, so only the faces that can bound are visited: faces
        with 1/n·u = 0 give lo = ±0 (no effect after the clamp) and hi = +inf (no effect)."""
        rays, polys = self._one_tables
        d_max = self.d_max
        best = []
        for _, _, wx, wy in rays:
            b = math.inf
            if wx is not None:
                b = _mn(b, (wx[0] - px) * wx[1])
            if wy is not None:
                b = _mn(b, (wy[0] - py) * wy[1])
            best.append(_mx(b, 0.0))
        if polys:
            per_ray = [math.inf] * len(rays)
            for cx, cy, reach2, circle2, planes, faces_by_ray in polys:
                qx, qy = px - cx, py - cy
                qd2 = qx * qx + qy * qy
                if not qd2 <= reach2:
                    continue
                room = [off - (nx * px + ny * py) for nx, ny, off in planes]
                for r, (ux, uy, _, _) in enumerate(rays):
                    ahead = -(ux * qx + uy * qy)
                    if not (qd2 <= circle2 or (ahead >= 0 and qd2 - ahead * ahead <= circle2)):
                        continue
                    entering, exiting, parallel = faces_by_ray[r]
                    if any(room[f] < 0 for f in parallel):
                        continue
                    t_lo = 0.0
                    for f, inv in entering:
                        lo = inv * room[f]
                        if lo > t_lo:
                            t_lo = lo
                    t_hi = d_max
                    for f, inv in exiting:
                        hi = inv * room[f] + 0.0
                        if hi < t_hi:
                            t_hi = hi
                    if t_lo <= t_hi + CONTACT_TOL and t_lo < per_ray[r]:
                        per_ray[r] = t_lo
            best = [_mn(b, t) for b, t in zip(best, per_ray, strict=True)]
        if discs:
            reach = d_max + radius + _CULL_SLACK
            reach_sq = reach * reach
            cc_r = radius * radius
            per_ray = [math.inf] * len(rays)
            for cx, cy in discs:
                rx, ry = cx - px, cy - py
                d2 = rx * rx + ry * ry
                if not d2 <= reach_sq:
                    continue
                cc = d2 - cc_r
                for r, (ux, uy, _, _) in enumerate(rays):
                    if cc <= 0:
                        t = 0.0
                    else:
                        b = ux * rx + uy * ry
                        disc = b * b - cc
                        t = b - math.sqrt(disc) if (disc >= 0 and b >= 0) else math.inf
                    per_ray[r] = _mn(per_ray[r], t)
            best = [_mn(b, t) for b, t in zip(best, per_ray, strict=True)]
        return [_mn(b, d_max) for b in best]

    def cast_batch(self, origins: np.ndarray, discs: np.ndarray | None = None, radius: float = 0.0) -> np.ndarray:
        """:meth:`cast` with numpy for any batch size (the reference the one-origin path is tested against)."""
        p = np.asarray(origins, dtype=np.float64)
        px, py = np.ascontiguousarray(p[:, 0]), np.ascontiguousarray(p[:, 1])
        best = self._walls(px, py)
        if self.polys.n_polygons:
            np.minimum(best, self._polygons(px, py), out=best)
        if discs is not None and np.shape(discs)[-2] > 0:
            np.minimum(best, self._discs(px, py, np.asarray(discs, dtype=np.float64), radius), out=best)
        np.minimum(best, self.d_max, out=best)
        return best.T

    def _walls(self, px: np.ndarray, py: np.ndarray) -> np.ndarray:
        best = np.full((self._n_rays, len(px)), np.inf, dtype=self.dtype)
        for (rays, ahead, inv), coord in zip(self._wall_cols, (px, py), strict=True):
            t = (ahead - coord) * inv
            best[rays] = np.minimum(best[rays], t)
        return np.maximum(best, 0.0, out=best)

    def _polygons(self, px: np.ndarray, py: np.ndarray) -> np.ndarray:
        # Gathers use np.take: several times faster than fancy indexing on these shapes.
        n, n_rays = len(px), self._n_rays
        # (origin, polygon) pairs within d_max of the polygon's bounding circle.
        ox = px - self._cx[:, None]
        oy = py - self._cy[:, None]
        d2 = ox * ox + oy * oy  # (P, N)
        pairs = np.flatnonzero(d2 <= self._reach2[:, None])
        if pairs.size == 0:
            return np.full((n_rays, n), np.inf, dtype=self.dtype)
        pair_poly = pairs // n
        qx, qy, qd2 = ox.take(pairs), oy.take(pairs), d2.take(pairs)
        # Rays that can meet the bounding circle: the origin is inside it, or the circle lies ahead and
        # the ray passes within its radius.
        ahead = -(self.directions[:, 0:1] * qx + self.directions[:, 1:2] * qy)  # (R, Q)
        circle2 = self._circle2.take(pair_poly)
        meets = (qd2 <= circle2) | ((ahead >= 0) & (qd2 - ahead * ahead <= circle2))
        triples = np.flatnonzero(meets)
        if triples.size == 0:
            return np.full((n_rays, n), np.inf, dtype=self.dtype)
        ray, pair = np.divmod(triples, len(pairs))
        poly = pair_poly.take(pair)
        origin = pairs.take(pair) - poly * n
        col = poly * n_rays + ray
        # The signed room n·x ≤ c leaves at each pair's origin, (F, Q) (elementwise, never a matmul: BLAS
        # picks size-dependent kernels, and env i's readings must not depend on the batch size).
        pair_origin = pairs - pair_poly * n
        room = np.take(self._off, pair_poly, axis=1) - (
            np.take(self._nx, pair_poly, axis=1) * px.take(pair_origin)
            + np.take(self._ny, pair_poly, axis=1) * py.take(pair_origin)
        )
        # The Cyrus–Beck clip of every triple over all faces at once, (F, T).
        room = np.take(room.astype(self.dtype), pair, axis=1)
        t_lo = (np.take(self._inv_in, col, axis=1) * room).max(axis=0)
        np.maximum(t_lo, 0.0, out=t_lo)
        t_out = np.take(self._inv_out, col, axis=1) * room
        t_out += np.take(self._off_out, col, axis=1)
        t_hi = t_out.min(axis=0)
        np.minimum(t_hi, self.d_max, out=t_hi)
        t_hi += CONTACT_TOL
        hit = t_lo <= t_hi
        hit &= ~(np.take(self._parallel, col, axis=1) & (room < 0)).any(axis=0)
        per_poly = np.full(self.polys.n_polygons * n_rays * n, np.inf, dtype=self.dtype)
        per_poly[(poly * n_rays + ray) * n + origin] = np.where(hit, t_lo, np.inf)
        return per_poly.reshape(self.polys.n_polygons, n_rays * n).min(axis=0).reshape(n_rays, n)

    def _discs(self, px: np.ndarray, py: np.ndarray, c: np.ndarray, radius: float) -> np.ndarray:
        n, n_rays, k = len(px), self._n_rays, c.shape[1]
        rx = c[:, :, 0].T - px  # (K, N)
        ry = c[:, :, 1].T - py
        d2 = rx * rx + ry * ry
        reach = self.d_max + radius + _CULL_SLACK
        pairs = np.flatnonzero(d2 <= reach * reach)  # discs beyond d_max cannot be seen
        if pairs.size == 0:
            return np.full((n_rays, n), np.inf)
        rx, ry, d2 = rx.take(pairs), ry.take(pairs), d2.take(pairs)
        b = self.directions[:, 0:1] * rx + self.directions[:, 1:2] * ry  # (R, Q): along-ray closest approach
        cc = d2 - radius * radius  # > 0 when the origin is outside the disc
        disc = b * b - cc
        with np.errstate(invalid="ignore"):
            t = b - np.sqrt(disc)  # NaN where the ray misses
        t = np.where((disc >= 0) & (b >= 0), t, np.inf)
        t = np.where(cc <= 0, 0.0, t)
        # pairs = disc·N + origin; slot of (disc, ray, origin) = (disc·R + ray)·N + origin.
        disc_idx, origin = np.divmod(pairs, n)
        slots = (disc_idx * n_rays) * n + origin + (np.arange(n_rays) * n)[:, None]
        per_disc = np.full(k * n_rays * n, np.inf)
        per_disc[slots] = t
        return per_disc.reshape(k, n_rays * n).min(axis=0).reshape(n_rays, n)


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


def clear_of_static(
    points: np.ndarray, polys: PolygonSet, width: float, height: float, margin: float
) -> np.ndarray:
    """True where points (M, 2) are at least ``margin`` from every polygon and wall (exact).

    Same answer as ``static_clearance(points) >= margin``, but cheap for most points: the largest face
    separation ``max_f(n·x − c)`` is a lower bound on the distance to a convex polygon, so only points
    within ``margin`` of some face line need the exact edge distances.
    """
    x = np.asarray(points, dtype=np.float64)
    ok = point_wall_clearance(x, width, height) >= margin
    if polys.n_polygons == 0:
        return ok
    nrm = polys.normals.reshape(-1, 2)
    sep = nrm[:, 0] * x[:, 0:1] + nrm[:, 1] * x[:, 1:2] - polys.offsets.reshape(-1)
    sep = sep.reshape(len(x), *polys.offsets.shape).max(axis=-1)
    near = ok & (sep < margin).any(axis=-1)
    if near.any():
        ok[near] = point_polygon_distance(x[near], polys).min(axis=-1) >= margin
    return ok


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


# ------------------------------------------------------------ circle primitives (tangents, crossings)
# Used by the exact tangent-visibility-graph lower bound (qnav.planners.bounds). All return NaN where the
# requested point does not exist, so callers can filter with np.isfinite.


def point_circle_tangents(points: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """Tangent points (M, 2, 2) on the circle (centre, radius) of the two tangents from each point (M, 2).

    ``[:, 0]`` is the tangent point counter-clockwise (in the x-right, y-down frame: by increasing angle
    ``atan2(y, x)``) of the centre→point direction, ``[:, 1]`` the other. NaN for points inside the circle;
    a point on the circle is its own (double) tangent point.
    """
    p = np.asarray(points, dtype=np.float64)
    d = p - np.asarray(centre, dtype=np.float64)
    dist = np.hypot(d[..., 0], d[..., 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        alpha = np.arccos(np.where(dist >= radius, np.minimum(radius / dist, 1.0), np.nan))
    base = np.arctan2(d[..., 1], d[..., 0])
    ang = np.stack([base + alpha, base - alpha], axis=-1)
    return np.asarray(centre, dtype=np.float64) + radius * np.stack([np.cos(ang), np.sin(ang)], axis=-1)


def circle_bitangents(c0: np.ndarray, r0: float, c1: np.ndarray, r1: float) -> np.ndarray:
    """The four common tangents of two circles as tangent-point pairs, shape (4, 2, 2).

    Entry ``[k, i]`` is the point where tangent k touches circle i. k = 0, 1 are the outer tangents
    (both circles on the same side), k = 2, 3 the inner ones (NaN when the circles overlap). A tangent line
    ``n·x = h`` touches circle i at ``c_i + σ_i r_i n``; equal h gives ``n·(c1 − c0) = σ0 r0 − σ1 r1``.
    """
    c0 = np.asarray(c0, dtype=np.float64)
    c1 = np.asarray(c1, dtype=np.float64)
    d = c1 - c0
    dist = float(np.hypot(d[0], d[1]))
    theta = float(np.arctan2(d[1], d[0]))
    out = np.full((4, 2, 2), np.nan)
    if dist == 0.0:
        return out
    for pair, (s0, s1) in enumerate(((1.0, 1.0), (1.0, -1.0))):
        k = s0 * r0 - s1 * r1
        if abs(k) > dist:
            continue
        phi = np.arccos(k / dist)
        for j, sign in enumerate((1.0, -1.0)):
            n = np.array([np.cos(theta + sign * phi), np.sin(theta + sign * phi)])
            out[2 * pair + j, 0] = c0 + s0 * r0 * n
            out[2 * pair + j, 1] = c1 + s1 * r1 * n
    return out


def segment_circle_crossings(p0: np.ndarray, p1: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """Parameters t (…, 2), t0 ≤ t1, where segments p0→p1 cross the circle; NaN outside [0, 1] or none."""
    p0 = np.asarray(p0, dtype=np.float64)
    d = np.asarray(p1, dtype=np.float64) - p0
    r0 = p0 - np.asarray(centre, dtype=np.float64)
    a = np.sum(d * d, axis=-1)
    b = np.sum(r0 * d, axis=-1)
    cc = np.sum(r0 * r0, axis=-1) - radius * radius
    disc = b * b - a * cc
    with np.errstate(divide="ignore", invalid="ignore"):
        root = np.sqrt(np.where(disc >= 0, disc, np.nan))
        t = np.stack([(-b - root) / a, (-b + root) / a], axis=-1)
    return np.where((t >= 0.0) & (t <= 1.0), t, np.nan)


def circle_circle_crossings(c0: np.ndarray, r0: float, centres: np.ndarray, r1: float) -> np.ndarray:
    """Crossing points (K, 2, 2) of the circle (c0, r0) with circles (centres (K, 2), r1); NaN if none."""
    c0 = np.asarray(c0, dtype=np.float64)
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 2)
    d = c - c0
    dist = np.hypot(d[:, 0], d[:, 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        along = (r0 * r0 - r1 * r1 + dist * dist) / (2 * dist)
        half = np.sqrt(np.where(r0 * r0 - along * along >= 0, r0 * r0 - along * along, np.nan))
        unit = d / dist[:, None]
    mid = c0 + along[:, None] * unit
    perp = np.stack([-unit[:, 1], unit[:, 0]], axis=1)
    return np.stack([mid + half[:, None] * perp, mid - half[:, None] * perp], axis=1)


# ------------------------------------------------------------ one query in pure Python (the n = 1 fast path)
# The functions below answer one segment / one origin with Python floats (IEEE doubles), performing the
# very operations of the vectorised code above in the same order, so the answers are equal bit for bit
# (tests/test_fast_single.py). numpy's maximum/minimum (element-wise and as axis reductions) return the
# second operand unless the first is strictly larger/smaller; _mx/_mn do the same, which fixes the sign
# of a zero on ties. No NaN reaches them: every branch numpy masks with ``where`` is a branch here.


def _mx(a: float, b: float) -> float:
    """``np.maximum(a, b)`` for non-NaN floats (ties, i.e. ±0, give b)."""
    return a if a > b else b


def _mn(a: float, b: float) -> float:
    """``np.minimum(a, b)`` for non-NaN floats (ties, i.e. ±0, give b)."""
    return a if a < b else b


def segment_polygon_contact_one(px: float, py: float, qx: float, qy: float, polys: PolygonSet) -> float:
    """The ``t`` of :func:`segment_polygon_contact` for the one segment (px, py)→(qx, qy) (inf when free)."""
    dx, dy = qx - px, qy - py
    seg_len = math.sqrt(dx * dx + dy * dy)
    best = math.inf
    for cx, cy, rad, faces in polys.scalar_rows:
        ox, oy = px - cx, py - cy
        reach = seg_len + rad
        if not ox * ox + oy * oy <= reach * reach:
            continue
        t_lo = t_hi = None
        blocked = False
        for nx, ny, off in faces:
            num = off - (nx * px + ny * py)
            den = nx * dx + ny * dy
            if den < 0:
                lo, hi = num / den, math.inf
            elif den > 0:
                lo, hi = 0.0, num / den
            else:
                lo, hi = 0.0, math.inf
                blocked = blocked or num < 0
            t_lo = lo if t_lo is None else _mx(t_lo, lo)
            t_hi = hi if t_hi is None else _mn(t_hi, hi)
        t_lo = _mx(t_lo, 0.0)
        t_hi = _mn(t_hi, 1.0)
        t = t_lo if (t_lo <= t_hi + CONTACT_TOL and not blocked) else math.inf
        best = _mn(best, t)
    return best


def segment_wall_contact_one(px: float, py: float, qx: float, qy: float, width: float, height: float) -> float:
    """:func:`segment_wall_contact` for the one segment (px, py)→(qx, qy)."""
    per_axis = []
    for p, q, size in ((px, qx, width), (py, qy, height)):
        d = q - p
        t_low = -p / d if d < 0 else math.inf
        t_high = (size - p) / d if d > 0 else math.inf
        per_axis.append(_mn(t_low, t_high))
    t = _mn(per_axis[0], per_axis[1])
    if px <= 0 or px >= width or py <= 0 or py >= height:
        t = 0.0
    return t if t <= 1.0 else math.inf


def moving_disc_contact_one(
    px: float,
    py: float,
    qx: float,
    qy: float,
    c0: list[tuple[float, float]],
    c1: list[tuple[float, float]],
    radius: float,
) -> float:
    """The ``t`` of :func:`moving_disc_contact` for one point moving (px, py)→(qx, qy) and discs c0→c1."""
    dpx, dpy = qx - px, qy - py
    r2 = radius * radius
    best = math.inf
    for (cx, cy), (ex, ey) in zip(c0, c1, strict=True):
        rx, ry = px - cx, py - cy
        vx = dpx - (ex - cx)
        vy = dpy - (ey - cy)
        a = vx * vx + vy * vy
        b = rx * vx + ry * vy
        cc = (rx * rx + ry * ry) - r2
        if cc <= 0:
            t = 0.0
        else:
            disc = b * b - a * cc
            t = math.inf
            if a > 0 and disc >= 0:
                t_enter = (-b - math.sqrt(_mx(disc, 0.0))) / a
                if t_enter >= 0 and t_enter <= 1.0:
                    t = t_enter
        best = _mn(best, t)
    return best
