"""The planner interface (OMPL-like): ``setup(problem)``, ``solve(termination)``, read the result."""

from __future__ import annotations

import abc

import numpy as np
from qnav.planners.problem import PlannerData, PlanningError, PlanResult, Problem, Termination


class Planner(abc.ABC):
    """Base class of every planner. Subclasses implement :meth:`_setup` and :meth:`_solve`.

    A planner is randomized through its own ``numpy.random.Generator`` seeded by ``seed``; the same seed
    on the same problem gives the same path.
    """

    #: Short display name used in the tables.
    name: str = "planner"

    def __init__(self, seed: int | None = None):
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.problem: Problem | None = None
        self.result: PlanResult | None = None

    def setup(self, problem: Problem) -> Planner:
        """Prepare for a problem (clears any previous search). Returns self for chaining."""
        if not isinstance(problem, Problem):
            raise PlanningError(f"{self.name}: setup needs a Problem, got {type(problem).__name__}")
        self.problem = problem
        self.result = None
        self._setup(problem)
        return self

    def solve(self, termination: Termination) -> PlanResult:
        """Plan until ``termination``; the result is also kept as :attr:`result`."""
        if self.problem is None:
            raise PlanningError(f"{self.name}: call setup(problem) before solve()")
        if not isinstance(termination, Termination):
            raise PlanningError(f"{self.name}: solve needs a Termination, got {type(termination).__name__}")
        self.result = self._solve(termination)
        return self.result

    # Convenience accessors mirroring OMPL's ProblemDefinition / PlannerData.
    @property
    def path(self) -> np.ndarray:
        return self._require_result().path

    @property
    def cost(self) -> float:
        return self._require_result().cost

    def planner_data(self) -> PlannerData | None:
        return self._require_result().planner_data

    def _require_result(self) -> PlanResult:
        if self.result is None:
            raise PlanningError(f"{self.name}: no result yet (call solve first)")
        return self.result

    @abc.abstractmethod
    def _setup(self, problem: Problem) -> None: ...

    @abc.abstractmethod
    def _solve(self, termination: Termination) -> PlanResult: ...
