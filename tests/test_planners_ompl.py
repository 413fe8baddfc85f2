"""OMPL's RRT* and FMT* as references: valid paths, infeasible problems, and agreement with ours."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("ompl")

from qnav.core.maps import load_map, parse_map
from qnav.planners import FMTStar, Problem, RRTStar, Termination, goal_cost
from qnav.planners.ompl_planners import OMPLFMTStar, OMPLRRTStar
from qnav.sim import geometry
from qnav.sim.world import BatchWorld, WorldConfig


def swept_free(problem: Problem, path: np.ndarray) -> bool:
    hit = geometry.segments_hit_static(
        path[:-1], path[1:], problem.polys, problem.width, problem.height, problem.balls, problem.ball_radius
    )
    return not hit.any()


@pytest.mark.parametrize("planner", ["rrt", "fmt"])
def test_ompl_paths_are_valid_and_come_with_planner_data(planner: str):
    problem = Problem(load_map("corridor"), (60, 100), (540, 520), balls=[(300, 520)])
    if planner == "rrt":
        res = OMPLRRTStar(seed=1).setup(problem).solve(Termination(iterations=600))
        assert res.iterations == 600
    else:
        res = OMPLFMTStar(seed=1, n_samples=800).setup(problem).solve()
    assert res.solved
    assert np.allclose(res.path[0], problem.start)
    assert np.hypot(*(res.path[-1] - problem.goal)) <= problem.goal_radius + 1e-9
    assert swept_free(problem, res.path)
    assert res.planner_data.n_vertices > 100 and len(res.planner_data.edges) > 0
    assert res.compute_time > 0


@pytest.mark.parametrize("planner", ["rrt", "fmt"])
def test_ompl_infeasible_problems_are_unsolved(planner: str):
    wall = parse_map(
        {
            "name": "w",
            "arena": {"width": 600, "height": 600},
            "polygons": [{"vertices": [[0, 280], [600, 280], [600, 320], [0, 320]]}],
        }
    )
    cases = [
        Problem(wall, (100, 100), (100, 500)),
        Problem(wall, (100, 300), (100, 500)),
        Problem(wall, (100, 100), (300, 300)),
    ]
    for problem in cases:
        if planner == "rrt":
            res = OMPLRRTStar(seed=2).setup(problem).solve(Termination(iterations=200))
        else:
            res = OMPLFMTStar(seed=2, n_samples=300).setup(problem).solve()
        assert not res.solved and len(res.path) == 0


def test_our_planners_agree_with_ompl_on_the_same_problems():
    """Mean cost within 3 % on the same problems (sampled environments of the default map)."""
    world = BatchWorld(6, WorldConfig(), seed=500)
    costs = {"rrt": [], "rrt_ompl": [], "fmt": [], "fmt_ompl": []}
    times = {k: 0.0 for k in costs}
    for e in range(6):
        problem = Problem.from_world(world, e)
        runs = {
            "rrt": RRTStar(seed=e).setup(problem).solve(Termination(iterations=800)),
            "rrt_ompl": OMPLRRTStar(seed=e).setup(problem).solve(Termination(iterations=800)),
            "fmt": FMTStar(seed=e, n_samples=1000).setup(problem).solve(Termination(iterations=10**9)),
            "fmt_ompl": OMPLFMTStar(seed=e, n_samples=1000).setup(problem).solve(),
        }
        for key, res in runs.items():
            assert res.solved, (key, e)
            costs[key].append(goal_cost(res.path, problem.goal, problem.goal_radius))
            times[key] += res.compute_time
    for ours, ref in (("rrt", "rrt_ompl"), ("fmt", "fmt_ompl")):
        ratio = np.mean(costs[ours]) / np.mean(costs[ref])
        assert abs(ratio - 1) < 0.03, (ours, ratio)
        assert times[ours] > 0 and times[ref] > 0


def test_the_one_segment_check_equals_the_vectorised_one():
    """Problem.segment_free_one (OMPL's callbacks) answers exactly as Problem.segments_free."""
    rng = np.random.default_rng(9)
    for seed in range(4):
        world = BatchWorld(1, WorldConfig(map="default", n_balls=6), seeds=[300 + seed])
        pr = Problem.from_world(world, 0)
        p0 = rng.uniform(-10, 610, (400, 2))
        p1 = np.where(rng.random((400, 1)) < 0.2, p0, p0 + rng.normal(0, 60, (400, 2)))
        want = pr.segments_free(p0, p1)
        got = [pr.segment_free_one(*a, *b) for a, b in zip(p0.tolist(), p1.tolist(), strict=True)]
        assert got == want.tolist()
