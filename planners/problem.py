"""The one planning-problem description shared by every planner, plus the result and termination types.

OMPL-like flow::

    problem = Problem.from_world(world, env=0)        # or Problem(map, start, goal, balls=...)
    planner = RRTStar(seed=1)
    planner.setup(problem)
    result = planner.solve(Termination(iterations=5000))
    result.solved, result.path, result.cost, result.compute_time, result.planner_data

Every collision query goes through :mod:`qnav.sim.geometry` (exact, closed contact: touching counts).
Balls are static discs for the planners (frozen at their current position), optionally inflated by
``ball_clearance`` when the caller re-plans among moving balls.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field

import numpy as np
from qnav.core import model
from qnav.core.errors import QnavError
from qnav.core.maps import Map, load_map
from qnav.sim import geometry


class PlanningError(QnavError):
    """A planning problem or planner option that cannot be used (bad numbers, unknown planner)."""


@dataclass(frozen=True)
class NoiseModel:
    """Linear Gaussian process model ``q[t+1] = A q[t] + B a[t] + w``, ``w ~ N(0, P_w)`` (docs/model.md).

    ``step`` is the largest per-axis displacement of one step (B = 30 px): a planned path is executed
    in steps of at most ``step`` px per axis along it (see :func:`qnav.planners.risk.execution_points`).
    """

    variance: float = model.NOISE_VARIANCE
    """P_w = variance · I (px²)."""
    a_matrix: tuple[tuple[float, float], tuple[float, float]] = ((1.0, 0.0), (0.0, 1.0))
    """The dynamics matrix A (the paper's A = I)."""
    step: float = model.B_GAIN

    @property
    def a(self) -> np.ndarray:
        return np.asarray(self.a_matrix, dtype=np.float64)

    @property
    def p_w(self) -> np.ndarray:
        return self.variance * np.eye(2)

    def covariances(self, n_steps: int) -> np.ndarray:
        """Σ[0..n_steps] (n_steps + 1, 2, 2) by ``Σ[t+1] = A Σ[t] Aᵀ + P_w`` from ``Σ[0] = 0``."""
        out = np.zeros((n_steps + 1, 2, 2))
        a, p_w = self.a, self.p_w
        for t in range(n_steps):
            out[t + 1] = a @ out[t] @ a.T + p_w
        return out


#: Default per-step risk budget Δ of the chance-constrained planners (paper silent; documented choice).
DEFAULT_RISK_BUDGET = 0.05


def _point(value: object, name: str) -> np.ndarray:
    try:
        p = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise PlanningError(f"{name} must be an (x, y) pair of numbers") from None
    if p.shape != (2,) or not np.all(np.isfinite(p)):
        raise PlanningError(f"{name} must be a finite (x, y) pair, got {value!r}")
    return p


@dataclass(eq=False)
class Problem:
    """A point robot on a map with static balls: from ``start`` into the goal ball ``(goal, goal_radius)``.

    ``noise`` None means a deterministic robot; the chance-constrained planners need a noise model.
    Infeasible problems (start or goal inside an obstacle, goal unreachable) are valid problems: every
    planner reports them as unsolved.
    """

    map: Map
    start: np.ndarray
    goal: np.ndarray
    balls: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    ball_radius: float = model.BALL_RADIUS
    goal_radius: float = model.GOAL_RADIUS
    noise: NoiseModel | None = None
    risk_budget: float = DEFAULT_RISK_BUDGET
    ball_clearance: float = 0.0
    """Extra px added to the ball radius for planning (re-planning among moving balls)."""

    def __post_init__(self) -> None:
        self.map = load_map(self.map)
        self.start = _point(self.start, "start")
        self.goal = _point(self.goal, "goal")
        try:
            balls = np.asarray(self.balls, dtype=np.float64).reshape(-1, 2)
        except (TypeError, ValueError):
            raise PlanningError("balls must be a list of (x, y) centres") from None
        if not np.all(np.isfinite(balls)):
            raise PlanningError("ball centres must be finite numbers")
        self.balls = balls
        for name in ("ball_radius", "goal_radius"):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value > 0):
                raise PlanningError(f"{name} must be a positive finite number, got {value!r}")
            setattr(self, name, value)
        if not (math.isfinite(self.ball_clearance) and self.ball_clearance >= 0):
            raise PlanningError(f"ball_clearance must be ≥ 0, got {self.ball_clearance!r}")
        if not (0 < self.risk_budget < 1):
            raise PlanningError(f"risk budget must be in (0, 1), got {self.risk_budget!r}")
        self.polys = geometry.PolygonSet.from_map(self.map)
        self.width = float(self.map.width)
        self.height = float(self.map.height)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_world(cls, world: object, env: int = 0, **options: object) -> Problem:
        """The current episode of ``world`` (a :class:`qnav.sim.world.BatchWorld`) env as a problem."""
        cfg = world.config  # type: ignore[attr-defined]
        noise = NoiseModel() if cfg.noise else None
        kwargs: dict = {
            "ball_radius": cfg.ball_radius,
            "goal_radius": cfg.goal_radius,
            "noise": noise,
        }
        kwargs.update(options)
        return cls(
            world.map,  # type: ignore[attr-defined]
            world.pos[env].copy(),  # type: ignore[attr-defined]
            world.goal[env].copy(),  # type: ignore[attr-defined]
            world.active_balls(env).copy(),  # type: ignore[attr-defined]
            **kwargs,
        )

    def with_changes(self, **changes: object) -> Problem:
        """A copy with some fields replaced (start, goal, balls, ...)."""
        fields = {
            "map": self.map,
            "start": self.start,
            "goal": self.goal,
            "balls": self.balls,
            "ball_radius": self.ball_radius,
            "goal_radius": self.goal_radius,
            "noise": self.noise,
            "risk_budget": self.risk_budget,
            "ball_clearance": self.ball_clearance,
        }
        fields.update(changes)
        return Problem(**fields)

    # ------------------------------------------------------------------ exact queries (sim/geometry)
    @property
    def planning_radius(self) -> float:
        return self.ball_radius + self.ball_clearance

    @property
    def size(self) -> np.ndarray:
        return np.array([self.width, self.height])

    def segments_free(self, p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
        """True where the segment p0→p1 (M, 2) touches no polygon, ball or wall (exact swept check)."""
        p0 = np.asarray(p0, dtype=np.float64).reshape(-1, 2)
        p1 = np.asarray(p1, dtype=np.float64).reshape(-1, 2)
        if len(p0) == 0:
            return np.zeros(0, dtype=bool)
        return ~geometry.segments_hit_static(
            p0, p1, self.polys, self.width, self.height, self.balls, self.planning_radius
        )

    def segment_free_one(self, px: float, py: float, qx: float, qy: float) -> bool:
        """:meth:`segments_free` of one segment in Python floats (the same exact checks, equal answers): what a
        per-call callback such as OMPL's validity checker should use, without numpy's per-call overhead."""
        if self.polys.n_polygons and geometry.segment_polygon_contact_one(px, py, qx, qy, self.polys) != math.inf:
            return False
        if geometry.segment_wall_contact_one(px, py, qx, qy, self.width, self.height) != math.inf:
            return False
        balls = self._ball_list
        return not balls or geometry.moving_disc_contact_one(px, py, qx, qy, balls, balls,
                                                             self.planning_radius) == math.inf

    @functools.cached_property
    def _ball_list(self) -> list[tuple[float, float]]:
        return [tuple(b) for b in self.balls.tolist()]

    def points_free(self, points: np.ndarray) -> np.ndarray:
        """True where points (M, 2) are strictly in free space (a zero-length segment of the same check)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        return self.segments_free(p, p)

    def relaxed_for_start(self, keep: float = 0.5) -> Problem:
        """This problem, with the ball clearance shrunk (if needed) so that the start is outside it.

        A robot re-planning among moving balls can find itself inside a ball's safety margin; planning
        with the margin shrunk to ``keep`` px less than its current gap (instead of dropping it) still
        forbids every move that gets closer to that ball.
        """
        if self.ball_clearance <= 0 or not len(self.balls):
            return self
        gap = float(np.min(np.hypot(*(self.balls - self.start).T))) - self.ball_radius
        if gap > self.ball_clearance:
            return self
        return self.with_changes(ball_clearance=max(gap - keep, 0.0))

    def in_goal(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        return np.hypot(*(p - self.goal).T) <= self.goal_radius

    def path_free(self, path: np.ndarray) -> bool:
        """The shared swept check of a whole polyline (True for a single free point)."""
        path = np.asarray(path, dtype=np.float64).reshape(-1, 2)
        if len(path) == 0:
            return False
        if len(path) == 1:
            return bool(self.points_free(path)[0])
        return bool(self.segments_free(path[:-1], path[1:]).all())


# ---------------------------------------------------------------------- termination, results
@dataclass(frozen=True)
class Termination:
    """When ``solve`` stops: after ``time_s`` seconds of CPU time and/or ``iterations`` iterations.

    Iterations are planner iterations (RRT*: samples drawn, as OMPL's ``numIterations``; FMT*: node
    expansions; RT-RRT*: tree expansions in this round). Whichever limit comes first ends the solve.
    """

    time_s: float | None = None
    iterations: int | None = None

    def __post_init__(self) -> None:
        if self.time_s is None and self.iterations is None:
            raise PlanningError("a termination condition needs a time budget and/or an iteration count")
        if self.time_s is not None and not (self.time_s > 0 and math.isfinite(self.time_s)):
            raise PlanningError(f"time budget must be a positive number of seconds, got {self.time_s!r}")
        if self.iterations is not None and (not isinstance(self.iterations, int) or self.iterations < 1):
            raise PlanningError(f"iteration count must be a positive integer, got {self.iterations!r}")

    def clock(self) -> TerminationClock:
        return TerminationClock(self)


class TerminationClock:
    """A running termination condition: ``done(iterations_so_far)``."""

    def __init__(self, term: Termination):
        self.term = term
        self.started = compute_clock()

    def done(self, iterations: int) -> bool:
        t = self.term
        if t.iterations is not None and iterations >= t.iterations:
            return True
        return t.time_s is not None and compute_clock() - self.started >= t.time_s


def compute_clock() -> float:
    """The clock of every compute time in qnav's planner comparison: this process's CPU time.

    ``time.process_time`` counts CPU seconds of the whole process (all its threads), so a planner that
    secretly used a second thread would be charged for it, and other load on a shared machine does not
    inflate the numbers. The tables process limits numpy/BLAS/onnxruntime to one thread.
    """
    return time.process_time()


@dataclass
class PlannerData:
    """The planner's graph: vertices (V, 2) and directed edges (E, 2) as vertex index pairs."""

    vertices: np.ndarray
    edges: np.ndarray

    @classmethod
    def from_parents(cls, vertices: np.ndarray, parents: np.ndarray) -> PlannerData:
        child = np.flatnonzero(parents >= 0)
        return cls(np.asarray(vertices).copy(), np.stack([parents[child], child], axis=1).astype(np.int64))

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)


@dataclass
class PlanResult:
    """What ``solve`` returns. An unsolved result has an empty path and infinite cost."""

    planner: str
    solved: bool
    path: np.ndarray
    """(L, 2) from the start to a point inside the goal ball (empty when unsolved)."""
    cost: float
    """Euclidean length of ``path`` (inf when unsolved)."""
    compute_time: float
    """CPU seconds spent in ``solve`` (:func:`compute_clock`)."""
    iterations: int = 0
    planner_data: PlannerData | None = None
    info: dict = field(default_factory=dict)

    @classmethod
    def unsolved(
        cls,
        planner: str,
        compute_time: float = 0.0,
        iterations: int = 0,
        planner_data: PlannerData | None = None,
        reason: str = "",
    ) -> PlanResult:
        return cls(
            planner,
            False,
            np.zeros((0, 2)),
            math.inf,
            compute_time,
            iterations,
            planner_data,
            {"reason": reason} if reason else {},
        )


def path_length(path: np.ndarray) -> float:
    """Euclidean length of a polyline (L, 2); inf for an empty path."""
    p = np.asarray(path, dtype=np.float64).reshape(-1, 2)
    if len(p) == 0:
        return math.inf
    return float(np.hypot(*np.diff(p, axis=0).T).sum())


def trim_to_goal(path: np.ndarray, goal: np.ndarray, goal_radius: float) -> np.ndarray:
    """The path up to the point where it first enters the goal ball (exact, via the disc contact test).

    The comparison tables measure every planner's path cost this way, so that neither a tree vertex deep
    inside the goal ball nor a discrete step's overshoot is counted. A path that never reaches the ball
    is returned unchanged.
    """
    p = np.asarray(path, dtype=np.float64).reshape(-1, 2)
    if len(p) == 0:
        return p
    g = np.asarray(goal, dtype=np.float64).reshape(1, 1, 2)
    if len(p) == 1:
        return p
    c = np.broadcast_to(g, (len(p) - 1, 1, 2))
    t, _ = geometry.moving_disc_contact(p[:-1], p[1:], c, c, goal_radius)
    hits = np.flatnonzero(np.isfinite(t))
    if hits.size == 0:
        return p
    k = int(hits[0])
    entry = p[k] + t[k] * (p[k + 1] - p[k])
    return np.vstack([p[: k + 1], entry[None]]) if t[k] > 0 else p[: k + 1].copy()


def goal_cost(path: np.ndarray, goal: np.ndarray, goal_radius: float) -> float:
    """Length of the path until it first enters the goal ball (inf when it never does)."""
    p = np.asarray(path, dtype=np.float64).reshape(-1, 2)
    if len(p) == 0:
        return math.inf
    trimmed = trim_to_goal(p, goal, goal_radius)
    if np.hypot(*(trimmed[-1] - np.asarray(goal))) > goal_radius + 1e-9:
        return math.inf
    return path_length(trimmed)
