"""OMPL's RRT* and FMT* (PyPI ``ompl`` 2.x, nanobind bindings) behind the same interface: trusted references.

The state space is ``RealVectorStateSpace(2)`` over the arena; written the way OMPL's own Python examples are:
a plain Python validity checker (the exact point test) and a Python ``ompl.base.MotionValidator`` subclass (the
exact swept check), both :meth:`Problem.segment_free_one` — the same exact geometry as our planners use, in
Python floats, so both search the same free space and OMPL's callbacks pay no numpy per-call overhead. The goal
is OMPL's ``GoalState`` with threshold = the goal radius (a ball). Planner settings are OMPL's defaults, except
``FMT.setExtendedFMT(False)`` so that a sample set without a solution is reported unsolved (as ours).
RRT* runs for a fixed number of iterations (``numIterations``), FMT* for ``n_samples`` samples.

OMPL's C++ code is the reference for *what* the algorithms compute. Its run time here includes one
Python callback per state and per motion check; it is reported as a ratio, not as C++ speed.
"""

from __future__ import annotations

import contextlib
import gc
import math

import numpy as np
from qnav.planners.problem import (
    PlannerData,
    PlanningError,
    PlanResult,
    Problem,
    Termination,
    compute_clock,
    path_length,
)

try:  # pragma: no cover - depends on the optional extra
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou

    OMPL_AVAILABLE = True
    ou.setLogLevel(ou.LogLevel.LOG_WARN)
except ImportError:  # pragma: no cover
    OMPL_AVAILABLE = False


def require_ompl() -> None:
    if not OMPL_AVAILABLE:
        raise PlanningError("OMPL is not installed: pip install 'qnav[planners]' (PyPI package 'ompl' ≥ 2.0)")


_seeded = False


def _seed_once(seed: int | None) -> None:
    """OMPL has one process-wide RNG seed that must be set before its first RNG is created."""
    global _seeded
    if not _seeded and seed is not None:
        ou.RNG.setSeed(int(seed) % (2**31 - 1) + 1)
    _seeded = True


class _OMPLPlanner:
    """Common setup: space, validity, exact motion validator, problem definition, planner data."""

    name = "OMPL"

    def __init__(self, seed: int | None = None):
        require_ompl()
        _seed_once(seed)
        self.seed = seed
        self.problem: Problem | None = None
        self.result: PlanResult | None = None

    def setup(self, problem: Problem) -> _OMPLPlanner:
        self.problem = problem
        return self

    def _make(self) -> tuple:
        problem = self.problem
        assert problem is not None
        space = ob.RealVectorStateSpace(2)
        bounds = ob.RealVectorBounds(2)
        bounds.setLow(0, 0.0)
        bounds.setHigh(0, problem.width)
        bounds.setLow(1, 0.0)
        bounds.setHigh(1, problem.height)
        space.setBounds(bounds)
        si = ob.SpaceInformation(space)

        free = problem.segment_free_one

        def valid(state: object) -> bool:
            x, y = state[0], state[1]  # type: ignore[index]
            return free(x, y, x, y)

        class ExactMotion(ob.MotionValidator):
            def checkMotion(self, s1: object, s2: object) -> bool:
                return free(s1[0], s1[1], s2[0], s2[1])  # type: ignore[index]

        si.setStateValidityChecker(valid)
        motion = ExactMotion(si)
        si.setMotionValidator(motion)
        si.setup()
        start = si.allocState()
        start[0], start[1] = float(problem.start[0]), float(problem.start[1])
        goal = si.allocState()
        goal[0], goal[1] = float(problem.goal[0]), float(problem.goal[1])
        pdef = ob.ProblemDefinition(si)
        pdef.setStartAndGoalStates(start, goal, problem.goal_radius)
        objective = ob.PathLengthOptimizationObjective(si)
        pdef.setOptimizationObjective(objective)
        return space, bounds, si, motion, pdef, objective, start, goal

    def _run(self, planner_cls: type, configure, termination_fn) -> PlanResult:
        problem = self.problem
        assert problem is not None
        if not problem.points_free(problem.start)[0]:
            return PlanResult.unsolved(self.name, 0.0, reason="start is not in free space")
        if not problem.points_free(problem.goal)[0]:
            # OMPL rejects an invalid goal state outright; the goal ball may still be reachable, but
            # the reference cannot express that: report unsolved rather than crash.
            return PlanResult.unsolved(self.name, 0.0, reason="goal centre is not in free space (OMPL GoalState)")
        objs = self._make()
        si, pdef = objs[2], objs[4]
        planner = planner_cls(si)
        configure(planner)
        planner.setProblemDefinition(pdef)
        planner.setup()
        ptc = ob.PlannerTerminationCondition(termination_fn(planner))
        t0 = compute_clock()
        status = planner.solve(ptc)
        elapsed = compute_clock() - t0
        pd = ob.PlannerData(si)
        planner.getPlannerData(pd)
        verts = np.array(
            [[pd.getVertex(i).getState()[0], pd.getVertex(i).getState()[1]] for i in range(pd.numVertices())]
        )
        edges = []
        for i in range(pd.numVertices()):
            with contextlib.suppress(TypeError, RuntimeError):  # a vertex without edge list
                for j in pd.getEdges(i):
                    edges.append((i, int(j)))
        data = PlannerData(verts, np.array(edges, dtype=np.int64).reshape(-1, 2))
        exact = bool(pdef.hasExactSolution())
        iterations = int(planner.numIterations()) if hasattr(planner, "numIterations") else 0
        path = np.zeros((0, 2))
        if exact:
            sol = pdef.getSolutionPath()
            path = np.array([[s[0], s[1]] for s in sol.getStates()])
        info = {"status": str(status)}
        del ptc, planner, pdef, si, objs
        gc.collect()
        if not exact:
            return PlanResult.unsolved(self.name, elapsed, iterations, data, f"OMPL: {info['status']}")
        return PlanResult(self.name, True, path, path_length(path), elapsed, iterations, data, info)


class OMPLRRTStar(_OMPLPlanner):
    """OMPL ``geometric.RRTstar`` with default settings, stopped after ``termination.iterations``."""

    name = "RRT* (OMPL)"

    def solve(self, termination: Termination) -> PlanResult:
        def make_ptc(planner: object):
            limit = termination.iterations if termination.iterations is not None else math.inf
            budget = termination.time_s if termination.time_s is not None else math.inf
            t0 = compute_clock()
            return lambda: planner.numIterations() >= limit or compute_clock() - t0 >= budget  # type: ignore[attr-defined]

        self.result = self._run(og.RRTstar, lambda p: None, make_ptc)
        return self.result


class OMPLFMTStar(_OMPLPlanner):
    """OMPL ``geometric.FMT`` (k-nearest, default radius multiplier) with ``n_samples`` samples."""

    name = "FMT* (OMPL)"

    def __init__(self, seed: int | None = None, n_samples: int = 5000):
        super().__init__(seed)
        self.n_samples = n_samples

    def solve(self, termination: Termination | None = None) -> PlanResult:
        def configure(p: object) -> None:
            p.setNumSamples(self.n_samples)  # type: ignore[attr-defined]
            p.setExtendedFMT(False)  # type: ignore[attr-defined]

        def make_ptc(planner: object):
            budget = termination.time_s if termination is not None and termination.time_s is not None else math.inf
            t0 = compute_clock()
            return lambda: compute_clock() - t0 >= budget

        self.result = self._run(og.FMT, configure, make_ptc)
        return self.result
