"""Baseline planners and lower bounds for the paper's comparison (``qnav.planners``).

One interface for all (OMPL-like): ``planner.setup(Problem(...))``, ``planner.solve(Termination(...))``
→ :class:`PlanResult` (path, cost, compute time, planner data). See ``docs/planners.md``.

* :class:`RRTStar`, :class:`FMTStar` — our own, numpy + a KD-tree, exact checks from ``qnav.sim.geometry``;
* :class:`RTRRTStar` — real-time RRT* rooted at the robot (per-step budget, rewiring queues, blocked
  edges, goal changes);
* :class:`CCRRTStar`, :class:`RobustFMTStar` — chance-constrained variants (Gaussian propagation, per-step
  risk budget);
* :class:`~qnav.planners.ompl_planners.OMPLRRTStar`, :class:`~qnav.planners.ompl_planners.OMPLFMTStar` —
  OMPL references (optional extra ``qnav[planners]``; import them from ``qnav.planners.ompl_planners``);
* :func:`visibility_graph_shortest_path`, :func:`lattice_bound` — the lower bounds;
* :mod:`qnav.planners.risk` — the risk of any path; :mod:`qnav.planners.rollout` — executing plans and
  policies in the world.
"""

from qnav.planners.base import Planner
from qnav.planners.bounds import VisibilityGraphPlanner, lattice_bound, visibility_graph_shortest_path
from qnav.planners.fmtstar import FMTStar, RobustFMTStar
from qnav.planners.problem import (
    DEFAULT_RISK_BUDGET,
    NoiseModel,
    PlannerData,
    PlanningError,
    PlanResult,
    Problem,
    Termination,
    compute_clock,
    goal_cost,
    path_length,
    trim_to_goal,
)
from qnav.planners.risk import RiskModel, RiskReport, monte_carlo_risk, path_risk, steps_risk
from qnav.planners.rrtstar import CCRRTStar, RRTStar
from qnav.planners.rtrrtstar import RTRRTStar

__all__ = [
    "DEFAULT_RISK_BUDGET",
    "CCRRTStar",
    "FMTStar",
    "NoiseModel",
    "PlanResult",
    "Planner",
    "PlannerData",
    "PlanningError",
    "Problem",
    "RRTStar",
    "RTRRTStar",
    "RiskModel",
    "RiskReport",
    "RobustFMTStar",
    "Termination",
    "VisibilityGraphPlanner",
    "compute_clock",
    "goal_cost",
    "lattice_bound",
    "monte_carlo_risk",
    "path_length",
    "path_risk",
    "steps_risk",
    "trim_to_goal",
    "visibility_graph_shortest_path",
]
