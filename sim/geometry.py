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
