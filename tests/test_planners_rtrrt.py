"""RT-RRT*: a moving goal, a ball crossing the path, blocked edges and re-rooting; online execution."""

from __future__ import annotations

import numpy as np
import pytest
from qnav.core import model
from qnav.core.maps import load_map
from qnav.core.model import Outcome
from qnav.planners import Problem, RTRRTStar, Termination
from qnav.planners.rollout import RTRRTAgent, box_limited_target, online_rollouts
from qnav.sim import geometry
from qnav.sim.world import WorldConfig

EMPTY = load_map("empty")
PER_STEP = Termination(iterations=150)


def step_hits(problem: Problem, p0: np.ndarray, p1: np.ndarray, c0: np.ndarray, c1: np.ndarray) -> bool:
    """The world's swept check for one step: polygons and walls, and balls moving c0 → c1."""
    static = geometry.segments_hit_static(p0[None], p1[None], problem.polys, problem.width, problem.height)[0]
    t, _ = geometry.moving_disc_contact(p0[None], p1[None], c0[None], c1[None], problem.ball_radius)
    return bool(static or np.isfinite(t[0]))


def drive(planner: RTRRTStar, problem: Problem, ball_at, goal_at, steps: int = 80):
    """Run the planner online: ``ball_at(k)`` / ``goal_at(k)`` give the balls and goal at step k."""
    pos = problem.start.copy()
    trace = [pos.copy()]
    for k in range(steps):
        balls, goal = ball_at(k), goal_at(k)
        if k:
            planner.update(robot=pos, balls=balls, goal=goal)
        res = planner.solve(PER_STEP)
        path = res.path if res.solved else res.info["partial_path"]
        target = box_limited_target(path, pos, model.B_GAIN, planner.check)
        if step_hits(problem, pos, target, balls, ball_at(k + 1)):
            return trace, "collision"
        pos = target
        trace.append(pos.copy())
        if np.hypot(*(pos - goal)) <= problem.goal_radius:
            return trace, "goal"
    return trace, "timeout"


def test_reaches_a_goal_that_jumps_and_then_moves():
    problem = Problem(load_map("default"), (60, 300), (540, 60))
    planner = RTRRTStar(seed=1).setup(problem)

    def goal_at(k: int) -> np.ndarray:
        if k < 5:
            return np.array([540.0, 60.0])
        return np.array([560.0 - 2.0 * (k - 5), 560.0])  # jumps to the bottom right, then drifts left

    trace, result = drive(planner, problem, lambda k: np.zeros((0, 2)), goal_at, steps=90)
    assert result == "goal"
    assert trace[-1][1] > 500  # it went to the new goal, not the first one


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_avoids_a_ball_that_crosses_its_path(seed: int):
    # The planner only sees where the ball is now; a margin of two ball steps (+1 px) keeps it safe.
    problem = Problem(EMPTY, (100, 300), (500, 300), ball_clearance=21.0)

    def ball_at(k: int) -> np.ndarray:
        return np.array([[300.0, 230.0 + 10.0 * k]])  # crosses y = 300 at k = 7, when a straight robot is there

    # A robot going straight would be hit: the crossing is real.
    straight = [np.array([100.0 + 30.0 * k, 300.0]) for k in range(15)]
    assert any(step_hits(problem, straight[k], straight[k + 1], ball_at(k), ball_at(k + 1)) for k in range(14))
    planner = RTRRTStar(seed=seed).setup(problem.with_changes(balls=ball_at(0)))
    _, result = drive(planner, problem, ball_at, lambda k: problem.goal, steps=80)
    assert result == "goal"


def test_blocked_edges_get_infinite_cost_and_rewiring_routes_around():
    problem = Problem(EMPTY, (100, 300), (500, 300))
    planner = RTRRTStar(seed=3).setup(problem)
    first = planner.solve(Termination(iterations=600))
    assert first.solved
    # Drop a ball onto the current path: its edges are blocked, the old goal route is gone.
    mid = first.path[len(first.path) // 2]
    planner.update(balls=mid[None])
    n = planner.n_nodes
    nodes = np.flatnonzero(planner.parent[:n] >= 0)
    assert planner.blocked[nodes].any()
    assert not np.isfinite(planner.cost_to_come[:n]).all()
    res = planner.solve(Termination(iterations=600))
    assert res.solved
    hit = geometry.segments_hit_static(res.path[:-1], res.path[1:], problem.polys, 600, 600, mid[None], 30.0)
    assert not hit.any()


def test_reroot_keeps_one_tree_rooted_at_the_robot():
    problem = Problem(EMPTY, (100, 100), (500, 500))
    planner = RTRRTStar(seed=4).setup(problem)
    planner.solve(Termination(iterations=300))
    robot = np.array([120.0, 125.0])
    planner.update(robot=robot)
    n = planner.n_nodes
    assert np.allclose(planner.index.points[planner.root], robot)
    assert planner.parent[planner.root] == -1
    assert (planner.parent[:n] >= 0).sum() == n - 1  # every other vertex has a parent: still a tree
    res = planner.solve(Termination(iterations=300))
    assert np.allclose(res.path[0], robot)


def test_online_rollouts_in_the_world_with_moving_balls():
    cfg = WorldConfig(map="default", n_balls=4, kappa=5.0)
    start, goal = np.array([60.0, 560.0]), np.array([540.0, 60.0])
    balls = np.array([[300.0, 300.0], [150.0, 300.0], [450.0, 300.0], [300.0, 560.0]])
    eps = online_rollouts(
        lambda s: RTRRTAgent(Termination(iterations=100), seed=s, ball_clearance=11.0),
        cfg,
        start,
        goal,
        balls,
        seeds=[1, 2],
    )
    for ep in eps:
        assert ep.outcome in (Outcome.GOAL, Outcome.BALL, Outcome.TIMEOUT)
        assert len(ep.compute_times) == ep.steps
        assert (np.abs(np.diff(ep.points, axis=0)) <= model.B_GAIN + 1e-9).all()
    assert any(ep.success for ep in eps)
