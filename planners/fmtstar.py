"""FMT* (Janson, Schmerling, Clark & Pavone 2015), k-nearest variant with OMPL's defaults, and Robust-FMT*.

1. Sample ``n_samples`` (default 5000) collision-free points uniformly; add the start; if no sample lies
   in the goal ball, add the goal centre (OMPL's ``assureGoalIsSampled``).
2. Neighbourhoods are the ``k = ⌈(2·r_m)^d · (e/d) · ln(n + 1)⌉`` nearest points (r_m = 1.1, d = 2;
   k = 51 for 2000 samples, like OMPL) from one KD-tree query for all points.
3. Lazy dynamic programming: expand the open vertex z of least cost; every unvisited neighbour x of z
   is connected to its open neighbour y minimising ``cost(y) + |y − x|``, if that one edge is admissible
   (x stays unvisited otherwise). Connected vertices join the open set after z's expansion. Stop when z
   is in the goal ball (solved) or the open set is empty (no path).

One expansion checks all of its candidate edges in one batched exact ``segments_hit_static`` call.
Robust-FMT* keeps the same search but an edge is admissible only if every execution sub-step stays
within the per-step risk budget, with Σ fixed by the parent's step clock (the chance-constrained FMT*
of the paper's comparison; docs/model.md).
"""

from __future__ import annotations

import heapq
import math

import numpy as np
from qnav.planners.base import Planner
from qnav.planners.problem import (
    NoiseModel,
    PlannerData,
    PlanResult,
    Problem,
    Termination,
    compute_clock,
    path_length,
)
from qnav.planners.risk import RiskModel, step_clock
from scipy.spatial import cKDTree

_UNVISITED, _OPEN, _CLOSED = 0, 1, 2


def sample_free(
    problem: Problem, n: int, rng: np.random.Generator, batch: int = 2048, max_batches: int = 500
) -> np.ndarray:
    """Up to ``n`` points drawn uniformly from the free space (rejection sampling, batched exact checks).

    Fewer come back only when the free space is almost empty (under ~n / (max_batches · batch) of the
    arena): the planner then searches what it has and reports unsolved if that is not enough.
    """
    out: list[np.ndarray] = []
    have = 0
    for _ in range(max_batches):
        if have >= n:
            break
        cand = rng.random((batch, 2)) * problem.size
        keep = cand[problem.points_free(cand)]
        out.append(keep)
        have += len(keep)
    pts = np.concatenate(out) if out else np.zeros((0, 2))
    return pts[:n]


class FMTStar(Planner):
    """FMT* over a fixed batch of samples; ``solve`` runs the search (iterations = expansions)."""

    name = "FMT*"

    def __init__(self, seed: int | None = None, n_samples: int = 5000, radius_multiplier: float = 1.1):
        super().__init__(seed)
        self.n_samples = n_samples
        self.radius_multiplier = radius_multiplier

    def _setup(self, problem: Problem) -> None:
        self.step = (problem.noise or NoiseModel()).step
        self.start_ok = bool(problem.points_free(problem.start)[0])
        self._prepared = False

    def _prepare(self) -> None:
        """Sampling and neighbourhoods: part of the measured solve time (OMPL samples inside solve too)."""
        problem = self.problem
        assert problem is not None
        samples = sample_free(problem, self.n_samples, self.rng)
        pts = np.vstack([problem.start[None], samples])
        if not problem.in_goal(samples).any() and problem.points_free(problem.goal)[0]:
            pts = np.vstack([pts, problem.goal[None]])
        n = len(pts)
        d = 2.0
        self.k = min(n - 1, math.ceil((2 * self.radius_multiplier) ** d * (math.e / d) * math.log(n + 1)))
        self.points = pts
        if self.k >= 1:
            _, nbrs = cKDTree(pts).query(pts, k=self.k + 1)
            self.neighbours = nbrs[:, 1:].astype(np.int64)  # drop self
        else:  # no free sample at all: only the start
            self.neighbours = np.zeros((n, 0), dtype=np.int64)
        self.cost_to_come = np.full(n, np.inf)
        self.parent = np.full(n, -1, dtype=np.int64)
        self.clock = np.zeros(n)
        self.state = np.zeros(n, dtype=np.int8)
        self.in_goal = problem.in_goal(pts)
        self.cost_to_come[0] = 0.0
        self.state[0] = _OPEN
        self.heap: list[tuple[float, int]] = [(0.0, 0)]
        self._prepared = True
        self.finished = False
        self.goal_node = -1

    def _admissible(self, parents: np.ndarray, xs: np.ndarray) -> np.ndarray:
        """Exact collision check of edges parents → xs (plus the risk test in Robust-FMT*)."""
        assert self.problem is not None
        return self.problem.segments_free(self.points[parents], self.points[xs])

    def _expand(self, z: int) -> None:
        x_near = self.neighbours[z]
        x_near = x_near[self.state[x_near] == _UNVISITED]
        if x_near.size:
            y_cand = self.neighbours[x_near]  # (X, k)
            open_mask = self.state[y_cand] == _OPEN
            dist = np.hypot(*(self.points[y_cand] - self.points[x_near][:, None, :]).transpose(2, 0, 1))
            via = np.where(open_mask, self.cost_to_come[y_cand] + dist, np.inf)
            best = np.argmin(via, axis=1)
            c_min = via[np.arange(len(x_near)), best]
            has = np.isfinite(c_min)
            xs, ys, cs = x_near[has], y_cand[has, best[has]], c_min[has]
            if xs.size:
                ok = self._admissible(ys, xs)
                xs, ys, cs = xs[ok], ys[ok], cs[ok]
                self.parent[xs] = ys
                self.cost_to_come[xs] = cs
                self.clock[xs] = self.clock[ys] + step_clock(self.points[ys], self.points[xs], self.step)
                self.state[xs] = _OPEN
                for x, c in zip(xs.tolist(), cs.tolist(), strict=True):
                    heapq.heappush(self.heap, (c, x))
        self.state[z] = _CLOSED

    def _solve(self, termination: Termination) -> PlanResult:
        t0 = compute_clock()
        problem = self.problem
        assert problem is not None
        if not self.start_ok:
            return PlanResult.unsolved(self.name, compute_clock() - t0, 0, None, "start is not in free space")
        if not self._prepared:
            self._prepare()
        clock = termination.clock()
        iterations = 0
        while not self.finished and not clock.done(iterations):
            while self.heap and self.state[self.heap[0][1]] != _OPEN:
                heapq.heappop(self.heap)
            if not self.heap:
                self.finished = True
                break
            z = self.heap[0][1]
            if self.in_goal[z]:
                self.finished = True
                self.goal_node = z
                break
            heapq.heappop(self.heap)
            self._expand(z)
            iterations += 1
        elapsed = compute_clock() - t0
        data = PlannerData.from_parents(self.points, self.parent)
        info = {"nodes": len(self.points), "k": self.k}
        if self.goal_node < 0:
            reason = "no path through the samples" if self.finished else "stopped before reaching the goal"
            return PlanResult.unsolved(self.name, elapsed, iterations, data, reason)
        chain = [self.goal_node]
        while self.parent[chain[-1]] >= 0:
            chain.append(int(self.parent[chain[-1]]))
        path = self.points[chain[::-1]].copy()
        return PlanResult(self.name, True, path, path_length(path), elapsed, iterations, data, info)


class RobustFMTStar(FMTStar):
    """FMT* with per-step chance constraints (risk budget Δ) under Gaussian state propagation."""

    name = "Robust-FMT*"

    def _setup(self, problem: Problem) -> None:
        super()._setup(problem)
        self.risk = RiskModel(problem, problem.noise or NoiseModel())
        self.budget = problem.risk_budget

    def _admissible(self, parents: np.ndarray, xs: np.ndarray) -> np.ndarray:
        ok = super()._admissible(parents, xs)
        if ok.any():
            worst, _ = self.risk.edges_max_risk(self.points[parents[ok]], self.clock[parents[ok]], self.points[xs[ok]])
            ok[ok] = worst <= self.budget
        return ok
