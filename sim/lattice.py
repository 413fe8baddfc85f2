"""Best path on the 8-action lattice: the most any policy with the paper's actions can achieve.

Without noise the robot can only visit ``q0 + B·(i, j)`` for integers i, j. A lattice search with the
same moves and the same swept collision check as the world (balls frozen at their t = 0 positions)
gives the shortest such path to any lattice point inside the goal ball.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass

import numpy as np
from qnav.sim import geometry, model


@dataclass(frozen=True)
class LatticePath:
    cost: float
    """Euclidean length in px (inf when no lattice path exists)."""
    points: np.ndarray
    """(L, 2) lattice points from the start to the first point inside the goal ball (empty if none)."""
    actions: list[int]
    """The action indices along the path."""

    @property
    def reachable(self) -> bool:
        return bool(np.isfinite(self.cost))


def lattice_shortest_path(
    start: np.ndarray,
    goal: np.ndarray,
    polys: geometry.PolygonSet,
    width: float,
    height: float,
    discs: np.ndarray | None = None,
    ball_radius: float = model.BALL_RADIUS,
    goal_radius: float = model.GOAL_RADIUS,
    step: float = model.B_GAIN,
) -> LatticePath:
    """Dijkstra over the lattice anchored at ``start`` with the 8 paper actions."""
    start = np.asarray(start, dtype=np.float64)
    goal = np.asarray(goal, dtype=np.float64)
    i_lo, i_hi = int(np.ceil(-start[0] / step)), int(np.floor((width - start[0]) / step))
    j_lo, j_hi = int(np.ceil(-start[1] / step)), int(np.floor((height - start[1]) / step))
    ii, jj = np.meshgrid(np.arange(i_lo, i_hi + 1), np.arange(j_lo, j_hi + 1), indexing="ij")
    nx, ny = ii.shape
    pts = start + step * np.stack([ii, jj], axis=-1).astype(np.float64)  # (nx, ny, 2)
    moves = model.ACTIONS.astype(np.int64)
    p0 = np.repeat(pts.reshape(-1, 1, 2), 8, axis=1)
    p1 = p0 + step * model.ACTIONS[None]
    free = ~geometry.segments_hit_static(
        p0.reshape(-1, 2), p1.reshape(-1, 2), polys, width, height, discs, ball_radius
    ).reshape(nx * ny, 8)
    in_goal = (np.linalg.norm(pts - goal, axis=-1) <= goal_radius).reshape(-1)
    step_cost = step * np.linalg.norm(model.ACTIONS, axis=1)

    source = (-i_lo) * ny + (-j_lo)
    dist = np.full(nx * ny, np.inf)
    parent = np.full(nx * ny, -1)
    parent_action = np.full(nx * ny, -1)
    dist[source] = 0.0
    heap = [(0.0, source)]
    target = -1
    while heap:
        d, u = heapq.heappop(heap)
        if d > dist[u]:
            continue
        if in_goal[u] and u != source:
            target = u
            break
        ui, uj = divmod(u, ny)
        for a in np.flatnonzero(free[u]):
            vi, vj = ui + moves[a, 0], uj + moves[a, 1]
            if not (0 <= vi < nx and 0 <= vj < ny):
                continue
            v = vi * ny + vj
            nd = d + step_cost[a]
            if nd < dist[v] - 1e-9:
                dist[v] = nd
                parent[v] = u
                parent_action[v] = a
                heapq.heappush(heap, (nd, v))
    if target < 0:
        return LatticePath(float("inf"), np.zeros((0, 2)), [])
    chain, actions = [target], []
    while chain[-1] != source:
        actions.append(int(parent_action[chain[-1]]))
        chain.append(int(parent[chain[-1]]))
    chain.reverse()
    actions.reverse()
    flat = pts.reshape(-1, 2)
    return LatticePath(float(dist[target]), flat[chain], actions)
