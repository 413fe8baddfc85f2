"""Best path on the 8-action lattice: the most any policy with the paper's actions can achieve.

Without noise the robot can only visit ``q0 + B·(i, j)`` for integers i, j. A lattice search with the
same moves and the same swept collision check as the world (balls frozen at their t = 0 positions)
gives the shortest such path to any lattice point inside the goal ball (what an episode walks until it
succeeds) and, with ``until="entry"``, the least length at which such a path first enters the goal ball
(the lower bound for costs measured to the ball's edge: a move of B px can cut through the ball's edge
and end outside it, so the path to the nearest inside point is not the earliest entry).
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass
from typing import Literal

import numpy as np
from qnav.core import model
from qnav.sim import geometry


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
    until: Literal["inside", "entry"] = "inside",
) -> LatticePath:
    """Dijkstra over the lattice anchored at ``start`` with the 8 paper actions.

    ``until="inside"``: the shortest path to a lattice point inside the goal ball. ``until="entry"``: the
    path with the least length until it first enters the ball, ``points`` ending there. Every lattice path
    first enters the ball on some free move u → v from a point u outside it, after ``dist(u) + t·|move|``;
    the minimum over those moves, with ``dist`` the lattice shortest distance, bounds the to-the-ball cost
    of every policy with these moves (the episode's success, an end point inside the ball, may come later).
    """
    if until not in ("inside", "entry"):
        raise ValueError(f"until must be 'inside' or 'entry', not {until!r}")
    goal = np.asarray(goal, dtype=np.float64)
    lat = Lattice(start, polys, width, height, discs, ball_radius, step)
    if until == "inside":
        in_goal = lat.inside(goal, goal_radius)
        dist, parent, parent_action, target = lat.dijkstra(stop=in_goal)
        return lat.path_to(target, dist, parent, parent_action)
    return lat.entry_path(goal, goal_radius, *lat.dijkstra(stop=None)[:3])


class Lattice:
    """The lattice points inside the arena, which of their 8 moves are free, and Dijkstra over them.

    Arguments as :func:`lattice_shortest_path`'s; build one to get both of its answers from one search.
    """

    def __init__(self, start, polys, width, height, discs=None, ball_radius=model.BALL_RADIUS, step=model.B_GAIN):
        start = np.asarray(start, dtype=np.float64)
        i_lo, i_hi = int(np.ceil(-start[0] / step)), int(np.floor((width - start[0]) / step))
        j_lo, j_hi = int(np.ceil(-start[1] / step)), int(np.floor((height - start[1]) / step))
        ii, jj = np.meshgrid(np.arange(i_lo, i_hi + 1), np.arange(j_lo, j_hi + 1), indexing="ij")
        self.nx, self.ny = ii.shape
        self.points = (start + step * np.stack([ii, jj], axis=-1).astype(np.float64)).reshape(-1, 2)
        p0 = np.repeat(self.points[:, None, :], 8, axis=1).reshape(-1, 2)
        self.free = ~geometry.segments_hit_static(
            p0, p0 + np.tile(step * model.ACTIONS, (len(self.points), 1)), polys, width, height, discs, ball_radius
        ).reshape(-1, 8)
        self.step = step
        self.step_cost = step * np.linalg.norm(model.ACTIONS, axis=1)
        self.source = (-i_lo) * self.ny + (-j_lo)

    def dijkstra(self, stop: np.ndarray | None):
        """Distances from the start; with ``stop`` (a mask) it ends at the first point popped in it."""
        moves = model.ACTIONS.astype(np.int64)
        n = len(self.points)
        dist = np.full(n, np.inf)
        parent = np.full(n, -1)
        parent_action = np.full(n, -1)
        dist[self.source] = 0.0
        heap = [(0.0, self.source)]
        target = -1
        while heap:
            d, u = heapq.heappop(heap)
            if d > dist[u]:
                continue
            if stop is not None and stop[u]:
                target = u
                break
            ui, uj = divmod(u, self.ny)
            for a in np.flatnonzero(self.free[u]):
                vi, vj = ui + moves[a, 0], uj + moves[a, 1]
                if not (0 <= vi < self.nx and 0 <= vj < self.ny):
                    continue
                v = vi * self.ny + vj
                nd = d + self.step_cost[a]
                if nd < dist[v] - 1e-9:
                    dist[v] = nd
                    parent[v] = u
                    parent_action[v] = a
                    heapq.heappush(heap, (nd, v))
        return dist, parent, parent_action, target

    def chain(self, parent: np.ndarray, parent_action: np.ndarray, target: int) -> tuple[list[int], list[int]]:
        """The point indices from the start to ``target`` and the actions between them."""
        chain, actions = [target], []
        while chain[-1] != self.source:
            actions.append(int(parent_action[chain[-1]]))
            chain.append(int(parent[chain[-1]]))
        chain.reverse()
        actions.reverse()
        return chain, actions

    def entry_and_inside(self, goal: np.ndarray, goal_radius: float) -> tuple[LatticePath, LatticePath]:
        """Both answers of :func:`lattice_shortest_path`, ``(entry, inside)``, from one full search.

        The full search pops the points in the same order as the one that stops at the first point inside
        the ball, so its inside path is the same one.
        """
        goal = np.asarray(goal, dtype=np.float64)
        dist, parent, parent_action, _ = self.dijkstra(stop=None)
        in_goal = self.inside(goal, goal_radius)
        target = int(np.argmin(np.where(in_goal, dist, np.inf))) if np.isfinite(dist[in_goal]).any() else -1
        inside = self.path_to(target, dist, parent, parent_action)
        return self.entry_path(goal, goal_radius, dist, parent, parent_action), inside

    def inside(self, goal: np.ndarray, goal_radius: float) -> np.ndarray:
        """Which points lie in the goal ball (never the start: a path has at least one move)."""
        in_goal = np.linalg.norm(self.points - goal, axis=-1) <= goal_radius
        in_goal[self.source] = False
        return in_goal

    def path_to(self, target: int, dist, parent, parent_action) -> LatticePath:
        """The searched path to point ``target`` (-1: none)."""
        if target < 0:
            return LatticePath(float("inf"), np.zeros((0, 2)), [])
        chain, actions = self.chain(parent, parent_action, target)
        return LatticePath(float(dist[target]), self.points[chain], actions)

    def entry_path(self, goal: np.ndarray, goal_radius: float, dist, parent, parent_action) -> LatticePath:
        """The path with the least length until it first enters the goal ball (full-search distances)."""
        outside = np.linalg.norm(self.points - goal, axis=-1) > goal_radius
        p0 = np.repeat(self.points[:, None, :], 8, axis=1)
        step_moves = self.step * model.ACTIONS
        t_in = geometry.segment_circle_crossings(p0, p0 + step_moves[None], goal, goal_radius)[..., 0]
        candidate = np.where(
            self.free & outside[:, None] & np.isfinite(dist)[:, None] & np.isfinite(t_in),
            dist[:, None] + np.nan_to_num(t_in, nan=0.0) * self.step_cost[None],
            np.inf,
        )
        u, a = divmod(int(np.argmin(candidate)), 8)
        if not np.isfinite(candidate[u, a]):
            return LatticePath(float("inf"), np.zeros((0, 2)), [])
        chain, actions = self.chain(parent, parent_action, u)
        entry = self.points[u] + t_in[u, a] * step_moves[a]
        return LatticePath(float(candidate[u, a]), np.vstack([self.points[chain], entry]), [*actions, int(a)])
