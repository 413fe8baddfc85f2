"""Exact range sensing: rays from many origins against the polygons, the discs and the walls at once
(:class:`RayCaster`), and the same for one origin in Python floats, equal bit for bit."""

from __future__ import annotations

import functools
import math

import numpy as np
from qnav.sim.geometry import _CULL_SLACK, CONTACT_TOL, PolygonSet, _mn, _mx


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
