"""Nearest-neighbour index for growing trees: a scipy KD-tree over most points plus a small linear buffer.

Inserting into a KD-tree is not supported by ``scipy.spatial.cKDTree``, so new points go to a buffer
that is searched by brute force; when the buffer exceeds ``rebuild_every`` points (or √n, whichever is
larger) the tree is rebuilt over all points. Queries merge both parts, so answers are always exact.
Removed points (RT-RRT* never removes; kept simple) are not supported.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree


class NeighbourIndex:
    """Exact nearest / k-nearest / radius queries over points added one at a time."""

    def __init__(self, capacity: int = 1024, rebuild_every: int = 128):
        self.points = np.zeros((max(capacity, 16), 2))
        self.n = 0
        self.rebuild_every = rebuild_every
        self._tree: cKDTree | None = None
        self._n_tree = 0

    def __len__(self) -> int:
        return self.n

    def add(self, point: np.ndarray) -> int:
        """Insert a point; returns its index (0, 1, 2, ... in insertion order)."""
        if self.n == len(self.points):
            self.points = np.concatenate([self.points, np.zeros_like(self.points)])
        self.points[self.n] = point
        self.n += 1
        if self.n - self._n_tree > max(self.rebuild_every, int(math.sqrt(self.n))):
            self._tree = cKDTree(self.points[: self.n])
            self._n_tree = self.n
        return self.n - 1

    def _buffer(self) -> tuple[np.ndarray, np.ndarray]:
        ids = np.arange(self._n_tree, self.n)
        return ids, self.points[self._n_tree : self.n]

    def nearest(self, q: np.ndarray) -> int:
        return int(self.k_nearest(q, 1)[0][0])

    def k_nearest(self, q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Indices and distances of the ``min(k, n)`` nearest points, nearest first."""
        k = min(k, self.n)
        ids_b, pts_b = self._buffer()
        d_b = np.hypot(*(pts_b - q).T) if len(pts_b) else np.zeros(0)
        if self._tree is not None:
            kt = min(k, self._n_tree)
            d_t, i_t = self._tree.query(q, k=kt)
            d_t, i_t = np.atleast_1d(d_t), np.atleast_1d(i_t)
            ids = np.concatenate([i_t, ids_b])
            dist = np.concatenate([d_t, d_b])
        else:
            ids, dist = ids_b, d_b
        order = np.argsort(dist, kind="stable")[:k]
        return ids[order].astype(np.int64), dist[order]

    def k_nearest_many(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """k-nearest for many queries (M, 2): indices and distances (M, min(k, n)), nearest first."""
        q = np.asarray(queries, dtype=np.float64).reshape(-1, 2)
        k = min(k, self.n)
        ids_b, pts_b = self._buffer()
        d_b = np.hypot(q[:, None, 0] - pts_b[None, :, 0], q[:, None, 1] - pts_b[None, :, 1])
        i_b = np.broadcast_to(ids_b, d_b.shape)
        if self._tree is not None:
            kt = min(k, self._n_tree)
            d_t, i_t = self._tree.query(q, k=kt)
            d_t, i_t = np.asarray(d_t).reshape(len(q), kt), np.asarray(i_t).reshape(len(q), kt)
            dist = np.concatenate([d_t, d_b], axis=1)
            ids = np.concatenate([i_t, i_b], axis=1)
        else:
            dist, ids = d_b, i_b
        order = np.argsort(dist, axis=1, kind="stable")[:, :k]
        return np.take_along_axis(ids, order, axis=1).astype(np.int64), np.take_along_axis(dist, order, axis=1)

    def within(self, q: np.ndarray, radius: float) -> np.ndarray:
        """Indices of all points within ``radius`` of q (unordered)."""
        ids_b, pts_b = self._buffer()
        near_b = ids_b[np.hypot(*(pts_b - q).T) <= radius] if len(pts_b) else ids_b
        if self._tree is None:
            return near_b
        return np.concatenate([np.asarray(self._tree.query_ball_point(q, radius), dtype=np.int64), near_b])
