"""RT-RRT* (Naderi, Rajamäki & Hämäläinen 2015): a real-time RRT* whose tree is rooted at the robot.

One planning round (``solve(termination)``, one per control step, under a per-step time budget):

* **expand**: sample (goal with probability ``goal_bias``, else uniform), steer from the nearest vertex
  by at most ``step_range``; if the edge is free, add the vertex (parent = the cheapest free neighbour)
  unless the neighbourhood is already dense (≥ ``k_max`` vertices and the nearest closer than ``r_s``),
  and queue it for **random rewiring** (queue Q_r): a queued vertex offers itself as a cheaper parent
  to its neighbours, and every improved neighbour is queued in turn;
* **rewire from the root** (queue Q_s): a breadth-first sweep from the root offering each visited
  vertex as a parent to its neighbours; the sweep restarts from the root when it is exhausted or when
  the root moves.

Between rounds :meth:`update` moves the root to the robot (re-rooting the tree at a new vertex at the
robot's position), replaces the balls (edges that touch a ball are **blocked**: cost-to-come ∞ for the
vertex and its subtree until a rewire routes around them) and changes the goal (the tree is kept; the
path is re-read for the new goal). The plan is the path to the cheapest vertex in the goal ball or, if
no reachable vertex is in it yet, to the reachable vertex closest to the goal (the paper's rule); the
robot takes one step along it.

All collision checks use the problem's exact swept check (:meth:`Problem.segments_free`); blocked-edge
updates use :func:`qnav.sim.geometry.moving_disc_contact` on every tree edge at once.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
from qnav.planners.base import Planner
from qnav.planners.problem import PlannerData, PlanResult, Problem, Termination, compute_clock, path_length
from qnav.planners.spatial import NeighbourIndex
from qnav.sim import geometry

COST_EPS = 1e-9


class RTRRTStar(Planner):
    """Real-time RRT* (see the module docstring). ``solve`` runs one round; ``update`` moves the world."""

    name = "RT-RRT*"

    def __init__(
        self,
        seed: int | None = None,
        goal_bias: float = 0.1,
        step_range: float = 80.0,
        k_max: int = 20,
        r_s: float = 30.0,
        rewire_share: float = 0.5,
    ):
        super().__init__(seed)
        self.goal_bias = goal_bias
        self.step_range = step_range
        self.k_max = k_max
        self.r_s = r_s
        self.rewire_share = rewire_share

    # ------------------------------------------------------------------ tree
    def _setup(self, problem: Problem) -> None:
        self.check = problem
        self.index = NeighbourIndex(capacity=2048)
        self.parent = np.full(2048, -1, dtype=np.int64)
        self.cost_to_come = np.zeros(2048)
        self.blocked = np.zeros(2048, dtype=bool)
        self.children: list[list[int]] = []
        self.root = self._add(problem.start, -1, False)
        self.q_rand: deque[int] = deque()
        self.q_root: deque[int] = deque()
        self.root_visited: set[int] = set()
        self.start_ok = bool(problem.points_free(problem.start)[0])
        self._relax_if_trapped()

    @property
    def n_nodes(self) -> int:
        return len(self.index)

    def _add(self, point: np.ndarray, parent: int, blocked: bool) -> int:
        i = self.index.add(point)
        if i >= len(self.parent):
            grow = len(self.parent)
            self.parent = np.concatenate([self.parent, np.full(grow, -1, dtype=np.int64)])
            self.cost_to_come = np.concatenate([self.cost_to_come, np.zeros(grow)])
            self.blocked = np.concatenate([self.blocked, np.zeros(grow, dtype=bool)])
        self.parent[i] = parent
        self.blocked[i] = blocked
        self.children.append([])
        if parent >= 0:
            self.children[parent].append(i)
            self.cost_to_come[i] = self._edge_cost(parent, i)
        else:
            self.cost_to_come[i] = 0.0
        return i

    def _edge_cost(self, parent: int, node: int) -> float:
        if self.blocked[node] or not math.isfinite(self.cost_to_come[parent]):
            return math.inf
        return float(self.cost_to_come[parent] + np.hypot(*(self.index.points[node] - self.index.points[parent])))

    def _propagate(self, node: int) -> None:
        """Recompute cost-to-come below ``node`` (handles ∞ for blocked edges)."""
        stack = list(self.children[node])
        while stack:
            j = stack.pop()
            self.cost_to_come[j] = self._edge_cost(int(self.parent[j]), j)
            stack.extend(self.children[j])

    def _set_parent(self, node: int, parent: int) -> None:
        old = int(self.parent[node])
        if old >= 0:
            self.children[old].remove(node)
        self.parent[node] = parent
        self.children[parent].append(node)
        self.blocked[node] = False  # only called for edges just checked free
        self.cost_to_come[node] = self._edge_cost(parent, node)
        self._propagate(node)

    def _recompute_all(self) -> None:
        self.cost_to_come[self.root] = 0.0
        self._propagate(self.root)

    # ------------------------------------------------------------------ world changes
    def update(
        self,
        robot: np.ndarray | None = None,
        balls: np.ndarray | None = None,
        goal: np.ndarray | None = None,
    ) -> None:
        """Move the root to the robot, replace the balls, change the goal; then refresh blocked edges."""
        problem = self.problem
        assert problem is not None
        changes: dict = {}
        if balls is not None:
            changes["balls"] = balls
        if goal is not None:
            changes["goal"] = goal
        if robot is not None:
            changes["start"] = robot
        if changes:
            problem = problem.with_changes(**changes)
            self.problem = problem
        self.check = problem
        self._relax_if_trapped()
        if robot is not None:
            self._move_root(np.asarray(robot, dtype=np.float64))
        self._refresh_blocked()

    def _relax_if_trapped(self) -> None:
        """Shrink the ball clearance while the robot itself is inside a ball's clearance zone."""
        problem = self.problem
        assert problem is not None
        self.check = problem.relaxed_for_start()
        self.start_ok = bool(self.check.points_free(problem.start)[0])

    def _move_root(self, robot: np.ndarray) -> None:
        old_root = self.root
        if np.array_equal(self.index.points[old_root], robot):
            return
        new_root = self._add(robot, -1, False)
        # The old root hangs below the new one; rewiring from the new root repairs the rest.
        self.parent[old_root] = new_root
        self.children[new_root].append(old_root)
        p = self.index.points
        self.blocked[old_root] = not self.check.segments_free(p[new_root], p[old_root])[0]
        self.root = new_root
        self.q_root.clear()
        self.root_visited.clear()

    def _refresh_blocked(self) -> None:
        """Re-check every tree edge against the current balls and recompute all costs."""
        n = self.n_nodes
        nodes = np.flatnonzero(self.parent[:n] >= 0)
        problem = self.check
        pts = self.index.points
        if len(problem.balls) and nodes.size:
            p0, p1 = pts[self.parent[nodes]], pts[nodes]
            c = np.broadcast_to(problem.balls, (len(nodes), *problem.balls.shape))
            t, _ = geometry.moving_disc_contact(p0, p1, c, c, problem.planning_radius)
            self.blocked[nodes] = np.isfinite(t)
        elif nodes.size:
            self.blocked[nodes] = False
        self.blocked[self.root] = False
        self._recompute_all()

    # ------------------------------------------------------------------ one round
    def _neighbour_radius(self) -> float:
        problem = self.problem
        assert problem is not None
        area = problem.width * problem.height
        return max(math.sqrt(area * self.k_max / (math.pi * max(self.n_nodes, 1))), self.r_s)

    def _sample(self) -> np.ndarray:
        problem = self.problem
        assert problem is not None
        if self.rng.random() < self.goal_bias:
            return problem.goal.copy()
        return self.rng.random(2) * problem.size

    def _expand(self) -> None:
        x = self._sample()
        near = self.index.nearest(x)
        p_near = self.index.points[near]
        d = float(np.hypot(*(x - p_near)))
        if d == 0.0:
            return
        if d > self.step_range:
            x = p_near + (x - p_near) * (self.step_range / d)
            d = self.step_range
        nbrs = self.index.within(x, self._neighbour_radius())
        if len(nbrs) >= self.k_max and d <= self.r_s:
            self.q_rand.append(near)
            return
        if near not in nbrs:
            nbrs = np.append(nbrs, near)
        pts = self.index.points[nbrs]
        free = self.check.segments_free(pts, np.broadcast_to(x, pts.shape))
        if not free.any():
            return
        via = np.where(free, self.cost_to_come[nbrs] + np.hypot(*(pts - x).T), np.inf)
        best = int(np.argmin(via))
        if not free[best]:
            best = int(np.flatnonzero(free)[0])
        new = self._add(x, int(nbrs[best]), False)
        self.q_rand.append(new)

    def _offer_as_parent(self, node: int) -> list[int]:
        """Rewire the neighbours of ``node`` that get cheaper through it; returns the rewired ones."""
        c_node = self.cost_to_come[node]
        if not math.isfinite(c_node):
            return []
        p = self.index.points
        nbrs = self.index.within(p[node], self._neighbour_radius())
        nbrs = nbrs[(nbrs != node) & (nbrs != self.parent[node]) & (nbrs != self.root)]
        if nbrs.size == 0:
            return []
        c_via = c_node + np.hypot(*(p[nbrs] - p[node]).T)
        better = c_via < self.cost_to_come[nbrs] - COST_EPS
        if not better.any():
            return []
        cand = nbrs[better]
        free = self.check.segments_free(np.broadcast_to(p[node], (len(cand), 2)), p[cand])
        done = []
        for j in cand[free].tolist():
            if self._is_ancestor(j, node):
                continue
            if c_node + float(np.hypot(*(p[j] - p[node]))) < self.cost_to_come[j] - COST_EPS:
                self._set_parent(j, node)
                done.append(j)
        return done

    def _is_ancestor(self, a: int, node: int) -> bool:
        while node >= 0:
            if node == a:
                return True
            node = int(self.parent[node])
        return False

    def _rewire_random(self) -> None:
        if self.q_rand:
            node = self.q_rand.popleft()
            self.q_rand.extend(self._offer_as_parent(node))

    def _rewire_root(self) -> None:
        if not self.q_root:
            self.root_visited = {self.root}
            self.q_root.append(self.root)
        node = self.q_root.popleft()
        self._offer_as_parent(node)
        for c in self.children[node]:
            if c not in self.root_visited:
                self.root_visited.add(c)
                self.q_root.append(c)

    def _solve(self, termination: Termination) -> PlanResult:
        t0 = compute_clock()
        problem = self.problem
        assert problem is not None
        clock = termination.clock()
        iterations = 0
        if self.start_ok:
            while True:
                self._expand()
                self._rewire_random()
                self._rewire_root()
                iterations += 1
                if clock.done(iterations):
                    break
        path, reaches = self.current_path()
        elapsed = compute_clock() - t0
        data = PlannerData.from_parents(self.index.points[: self.n_nodes], self.parent[: self.n_nodes])
        info = {"nodes": self.n_nodes, "partial_path": path, "root": self.root}
        if not reaches:
            reason = "start is not in free space" if not self.start_ok else "no reachable vertex in the goal ball yet"
            result = PlanResult.unsolved(self.name, elapsed, iterations, data, reason)
            result.info.update(info)
            return result
        return PlanResult(self.name, True, path, path_length(path), elapsed, iterations, data, info)

    def current_path(self) -> tuple[np.ndarray, bool]:
        """Path from the root to the best goal vertex (True), else to the reachable vertex nearest goal."""
        problem = self.problem
        assert problem is not None
        n = self.n_nodes
        pts = self.index.points[:n]
        reachable = np.isfinite(self.cost_to_come[:n])
        in_goal = problem.in_goal(pts) & reachable
        if in_goal.any():
            ids = np.flatnonzero(in_goal)
            target, reaches = int(ids[np.argmin(self.cost_to_come[ids])]), True
        else:
            ids = np.flatnonzero(reachable)
            target, reaches = int(ids[np.argmin(np.hypot(*(pts[ids] - problem.goal).T))]), False
        chain = [target]
        while chain[-1] != self.root and self.parent[chain[-1]] >= 0:
            chain.append(int(self.parent[chain[-1]]))
        return pts[chain[::-1]].copy(), reaches
