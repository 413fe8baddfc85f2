"""RRT*, FMT*, CC-RRT*, Robust-FMT*, RT-RRT*: valid paths, convergence, bad input, infeasible problems."""

from __future__ import annotations

import math

import numpy as np
import pytest
from qnav.core.errors import QnavError
from qnav.core.maps import load_map, parse_map
from qnav.planners import (
    CCRRTStar,
    FMTStar,
    NoiseModel,
    PlanningError,
    Problem,
    RobustFMTStar,
    RRTStar,
    RTRRTStar,
    Termination,
    goal_cost,
    lattice_bound,
    trim_to_goal,
    visibility_graph_shortest_path,
)
from qnav.sim import geometry


def make_map(*polygons: list[list[float]], name: str = "hand") -> object:
    return parse_map(
        {
            "name": name,
            "arena": {"width": 600, "height": 600},
            "polygons": [{"vertices": v} for v in polygons],
        }
    )


SQUARE = make_map([[250, 200], [350, 200], [350, 400], [250, 400]], name="square")
WALL = make_map([[0, 280], [600, 280], [600, 320], [0, 320]], name="wall")
BIG_BLOCK = make_map([[200, 200], [400, 200], [400, 400], [200, 400]], name="block")

PLANNERS = {
    "RRT*": (lambda s: RRTStar(seed=s), Termination(iterations=1500)),
    "FMT*": (lambda s: FMTStar(seed=s, n_samples=1500), Termination(iterations=10**9)),
    "CC-RRT*": (lambda s: CCRRTStar(seed=s), Termination(iterations=1500)),
    "Robust-FMT*": (lambda s: RobustFMTStar(seed=s, n_samples=1500), Termination(iterations=10**9)),
    "RT-RRT*": (lambda s: RTRRTStar(seed=s), Termination(iterations=1500)),
}


def shared_swept_check(problem: Problem, path: np.ndarray) -> bool:
    """The world's own exact check, independent of the planners' Problem helpers."""
    p = np.asarray(path)
    hit = geometry.segments_hit_static(
        p[:-1], p[1:], problem.polys, problem.width, problem.height, problem.balls, problem.ball_radius
    )
    return not hit.any()


@pytest.mark.parametrize("name", list(PLANNERS))
@pytest.mark.parametrize("case", ["corridor", "balls"])
def test_paths_are_collision_free_and_reach_the_goal(name: str, case: str):
    if case == "corridor":
        problem = Problem(load_map("corridor"), (60, 100), (540, 520), noise=NoiseModel())
    else:
        problem = Problem(SQUARE, (60, 300), (540, 300), balls=[(150, 300), (450, 250), (300, 500)], noise=NoiseModel())
    factory, term = PLANNERS[name]
    res = factory(3).setup(problem).solve(term)
    assert res.solved, res.info
    assert np.allclose(res.path[0], problem.start)
    assert np.hypot(*(res.path[-1] - problem.goal)) <= problem.goal_radius
    assert shared_swept_check(problem, res.path)
    assert res.cost == pytest.approx(float(np.hypot(*np.diff(res.path, axis=0).T).sum()))
    assert res.compute_time > 0
    vg = visibility_graph_shortest_path(problem)
    assert goal_cost(res.path, problem.goal, problem.goal_radius) >= vg.cost - 1e-6
    data = res.planner_data
    assert data is not None and data.n_vertices >= len(res.path)


def test_costs_approach_the_visibility_graph_optimum():
    problem = Problem(SQUARE, (100, 300), (500, 300))
    optimum = visibility_graph_shortest_path(problem).cost
    for factory in (lambda n, s: FMTStar(seed=s, n_samples=n), lambda n, s: RRTStar(seed=s)):
        means = []
        for n in (150, 600, 3000):
            term = Termination(iterations=10**9) if isinstance(factory(1, 0), FMTStar) else Termination(iterations=n)
            costs = []
            for seed in range(3):
                res = factory(n, seed).setup(problem).solve(term)
                assert res.solved
                costs.append(goal_cost(res.path, problem.goal, problem.goal_radius))
            means.append(float(np.mean(costs)))
        gaps = [m / optimum - 1 for m in means]
        assert all(g >= -1e-9 for g in gaps)
        assert gaps[2] < gaps[0]
        assert gaps[2] < 0.03, gaps


@pytest.mark.parametrize("cls", [RRTStar, CCRRTStar])
def test_batched_rrt_star_builds_exactly_the_sequential_tree(cls: type):
    problem = Problem(load_map("default"), (50, 50), (550, 550), balls=[(300, 300), (150, 450)], noise=NoiseModel())
    trees = []
    for max_batch in (1, 32):
        planner = cls(seed=7, max_batch=max_batch).setup(problem)
        res = planner.solve(Termination(iterations=1500))
        n = planner.n_nodes
        trees.append((planner.index.points[:n].copy(), planner.parent[:n].copy(), planner.clock[:n].copy(), res.cost))
    (p1, par1, c1, cost1), (p2, par2, c2, cost2) = trees
    assert np.array_equal(p1, p2)
    assert np.array_equal(par1, par2)
    assert np.array_equal(c1, c2)
    assert cost1 == cost2


def test_same_seed_same_path_and_solve_continues_the_search():
    problem = Problem(SQUARE, (100, 300), (500, 300))
    a = RRTStar(seed=5).setup(problem).solve(Termination(iterations=400))
    b = RRTStar(seed=5).setup(problem).solve(Termination(iterations=400))
    assert np.array_equal(a.path, b.path)
    planner = RRTStar(seed=5).setup(problem)
    first = planner.solve(Termination(iterations=200))
    second = planner.solve(Termination(iterations=800))
    assert second.iterations == 800 and planner.total_iterations == 1000
    assert second.cost <= first.cost + 1e-9 if first.solved else second.solved


def test_time_budget_stops_the_search():
    problem = Problem(SQUARE, (100, 300), (500, 300))
    res = RRTStar(seed=1).setup(problem).solve(Termination(time_s=0.05))
    assert 0 < res.iterations < 100000
    assert res.compute_time >= 0.05


def test_chance_constrained_planners_go_around_a_risky_gap():
    # A 24 px gap between two blocks: taking it violates a 1 % per-step budget once σ has grown, so
    # CC-RRT* and Robust-FMT* go around the blocks while the plain planners take the gap.
    from qnav.planners.risk import path_risk

    gap = make_map([[250, 100], [350, 100], [350, 288], [250, 288]], [[250, 312], [350, 312], [350, 500], [250, 500]])
    problem = Problem(gap, (60, 300), (540, 300), noise=NoiseModel(), risk_budget=0.01)
    plain = FMTStar(seed=2, n_samples=2000).setup(problem).solve(Termination(iterations=10**9))
    robust = RobustFMTStar(seed=2, n_samples=2000).setup(problem).solve(Termination(iterations=10**9))
    cc = CCRRTStar(seed=2).setup(problem).solve(Termination(iterations=2000))
    assert plain.solved and robust.solved and cc.solved
    assert path_risk(problem, plain.path).maximum > 0.05
    for res in (robust, cc):
        assert path_risk(problem, res.path).maximum <= 0.01 + 1e-12
        assert res.cost > plain.cost + 100  # the detour round a block
        assert shared_swept_check(problem, res.path)


# ---------------------------------------------------------------------- bad input and infeasible problems
INFEASIBLE = {
    "goal ball inside a polygon": Problem(BIG_BLOCK, (100, 100), (300, 300)),
    "no path (a wall across the arena)": Problem(WALL, (100, 100), (100, 500)),
    "start inside a polygon": Problem(BIG_BLOCK, (300, 300), (500, 500)),
    "start inside a ball": Problem(load_map("empty"), (100, 100), (500, 500), balls=[(110, 100)]),
}


@pytest.mark.parametrize("case", list(INFEASIBLE))
@pytest.mark.parametrize("name", list(PLANNERS))
def test_infeasible_problems_are_reported_unsolved(case: str, name: str):
    problem = INFEASIBLE[case].with_changes(noise=NoiseModel())
    factory, _ = PLANNERS[name]
    term = Termination(iterations=300)
    res = factory(0).setup(problem).solve(term)
    assert not res.solved
    assert len(res.path) == 0 and math.isinf(res.cost)


@pytest.mark.parametrize("case", list(INFEASIBLE))
def test_infeasible_problems_bounds(case: str):
    problem = INFEASIBLE[case]
    assert not visibility_graph_shortest_path(problem).solved
    assert not lattice_bound(problem).solved


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"start": (float("nan"), 1.0)}, "start"),
        ({"goal": (1.0,)}, "goal"),
        ({"goal_radius": -1.0}, "goal_radius"),
        ({"balls": [[1.0, float("inf")]]}, "ball"),
        ({"risk_budget": 1.5}, "risk budget"),
    ],
)
def test_bad_problem_input_is_a_one_line_user_error(kwargs: dict, message: str):
    base = {"map": "default", "start": (50.0, 50.0), "goal": (500.0, 500.0)}
    base.update(kwargs)
    with pytest.raises(PlanningError, match=message) as err:
        Problem(**base)
    assert isinstance(err.value, QnavError)
    assert "\n" not in str(err.value)


def test_bad_termination_and_call_order():
    with pytest.raises(PlanningError, match="termination"):
        Termination()
    with pytest.raises(PlanningError, match="iteration"):
        Termination(iterations=0)
    with pytest.raises(PlanningError, match="time"):
        Termination(time_s=-1)
    with pytest.raises(PlanningError, match="setup"):
        RRTStar().solve(Termination(iterations=1))
    with pytest.raises(PlanningError, match="Problem"):
        RRTStar().setup("not a problem")  # type: ignore[arg-type]


def test_trim_to_goal_stops_at_the_goal_circle():
    path = np.array([[0.0, 0.0], [100.0, 0.0], [200.0, 0.0]])
    trimmed = trim_to_goal(path, np.array([150.0, 0.0]), 30.0)
    assert np.allclose(trimmed[-1], [120.0, 0.0])
    assert goal_cost(path, np.array([150.0, 0.0]), 30.0) == pytest.approx(120.0)
    assert math.isinf(goal_cost(path, np.array([150.0, 100.0]), 30.0))
