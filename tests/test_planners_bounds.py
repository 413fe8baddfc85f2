"""Lower bounds on hand-computed maps, and the circle primitives they are built from (sim/geometry)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from qnav.core.maps import parse_map
from qnav.core.model import ACTIONS, B_GAIN
from qnav.planners import Problem, circles, goal_cost, lattice_bound, visibility_graph_shortest_path
from qnav.sim import geometry
from qnav.sim.lattice import Lattice, lattice_shortest_path
from qnav.sim.world import BatchWorld, WorldConfig


def make_map(*polygons: list[list[float]], name: str = "hand") -> object:
    return parse_map(
        {
            "name": name,
            "arena": {"width": 600, "height": 600},
            "polygons": [{"vertices": v} for v in polygons],
        }
    )


EMPTY = make_map(name="empty")
SQUARE = make_map([[250, 250], [350, 250], [350, 350], [250, 350]], name="square")


# ---------------------------------------------------------------------- circle primitives
def test_point_circle_tangents_touch_the_circle_at_right_angles():
    c = np.array([300.0, 300.0])
    pts = np.array([[100.0, 300.0], [300.0, 500.0], [420.0, 170.0]])
    tan = circles.point_circle_tangents(pts, c, 50.0)
    for p, pair in zip(pts, tan, strict=True):
        for t in pair:
            assert np.hypot(*(t - c)) == pytest.approx(50.0)
            assert np.dot(t - c, p - t) == pytest.approx(0.0, abs=1e-7)  # radius ⟂ tangent
        assert not np.allclose(pair[0], pair[1])
    inside = circles.point_circle_tangents(np.array([[310.0, 300.0]]), c, 50.0)
    assert np.isnan(inside).all()


def test_circle_bitangents_outer_and_inner():
    c0, c1 = np.array([100.0, 300.0]), np.array([400.0, 300.0])
    bt = circles.circle_bitangents(c0, 30.0, c1, 30.0)
    outer = bt[:2]
    # Equal radii: the outer tangents are parallel to the centre line, at ±r.
    assert sorted(outer[:, 0, 1].tolist()) == pytest.approx([270.0, 330.0])
    assert np.allclose(outer[:, 0, 1], outer[:, 1, 1])
    for pair in bt:
        t0, t1 = pair
        u = (t1 - t0) / np.hypot(*(t1 - t0))
        assert np.dot(t0 - c0, u) == pytest.approx(0.0, abs=1e-7)
        assert np.dot(t1 - c1, u) == pytest.approx(0.0, abs=1e-7)
        assert np.hypot(*(t0 - c0)) == pytest.approx(30.0)
        assert np.hypot(*(t1 - c1)) == pytest.approx(30.0)
    overlapping = circles.circle_bitangents(c0, 30.0, c0 + np.array([40.0, 0.0]), 30.0)
    assert np.isfinite(overlapping[:2]).all() and np.isnan(overlapping[2:]).all()


def test_segment_and_circle_crossings():
    t = geometry.segment_circle_crossings(np.array([[0.0, 0.0]]), np.array([[10.0, 0.0]]), np.array([5.0, 0.0]), 2.0)
    assert t[0] == pytest.approx([0.3, 0.7])
    miss = geometry.segment_circle_crossings(np.array([[0.0, 5.0]]), np.array([[10.0, 5.0]]), np.array([5.0, 0.0]), 2.0)
    assert np.isnan(miss).all()
    cc = circles.circle_circle_crossings(np.array([0.0, 0.0]), 5.0, np.array([[8.0, 0.0], [20.0, 0.0]]), 5.0)
    assert sorted(cc[0, :, 1].tolist()) == pytest.approx([-3.0, 3.0])
    assert np.allclose(cc[0, :, 0], 4.0)
    assert np.isnan(cc[1]).all()


# ---------------------------------------------------------------------- visibility graph
def test_visibility_graph_open_space_is_the_straight_line_to_the_ball():
    res = visibility_graph_shortest_path(Problem(EMPTY, (100, 300), (500, 300), goal_radius=30))
    assert res.solved
    assert res.cost == pytest.approx(370.0)


def test_visibility_graph_around_a_square():
    res = visibility_graph_shortest_path(Problem(SQUARE, (100, 300), (500, 300)))
    expected = math.hypot(150, 50) + 100 + (math.hypot(150, 50) - 30)
    assert res.cost == pytest.approx(expected, rel=1e-9)
    # It bends at two vertices of the square.
    assert any(np.allclose(p, [250, 250]) or np.allclose(p, [250, 350]) for p in res.path)


def test_visibility_graph_around_a_disc_uses_tangents_and_an_arc():
    d, r = 200.0, 50.0
    res = visibility_graph_shortest_path(Problem(EMPTY, (100, 300), (500, 300), balls=[(300, 300)], ball_radius=r))
    expected = 2 * math.sqrt(d * d - r * r) + r * (math.pi - 2 * math.acos(r / d)) - 30
    assert res.cost == pytest.approx(expected, rel=1e-7)


def test_visibility_graph_between_two_discs_and_a_polygon_is_a_lower_bound_of_the_lattice():
    prob = Problem(SQUARE, (60, 300), (540, 300), balls=[(300, 200), (300, 420)], ball_radius=30)
    vg = visibility_graph_shortest_path(prob)
    lat = lattice_bound(prob)
    assert vg.solved and lat.solved
    assert vg.cost <= lat.cost + 1e-9
    assert vg.cost >= 540 - 60 - 30  # never below the straight line


def test_visibility_graph_goal_ball_overlapping_a_polygon():
    # Goal centre 20 px right of the square: the goal ball reaches into it; the path ends on the circle.
    prob = Problem(SQUARE, (100, 300), (370, 300))
    res = visibility_graph_shortest_path(prob)
    assert res.solved
    assert np.hypot(*(res.path[-1] - prob.goal)) == pytest.approx(30.0)
    # Any path must get round the square; the optimum touches the goal circle next to it.
    assert res.cost > math.hypot(150, 50)


def test_visibility_graph_walls_and_wall_touching_polygons():
    corridor = parse_map(
        {
            "name": "c",
            "arena": {"width": 600, "height": 600},
            "polygons": [{"vertices": [[0, 280], [500, 280], [500, 320], [0, 320]]}],
        }
    )
    res = visibility_graph_shortest_path(Problem(corridor, (100, 200), (100, 400)))
    expected = math.hypot(400, 80) + 40 + math.hypot(400, 80) - 30
    assert res.cost == pytest.approx(expected, rel=1e-9)


def test_visibility_graph_unreachable_and_degenerate_cases():
    wall = make_map([[0, 280], [600, 280], [600, 320], [0, 320]])
    assert not visibility_graph_shortest_path(Problem(wall, (100, 200), (100, 400))).solved
    assert not visibility_graph_shortest_path(Problem(SQUARE, (300, 300), (500, 500))).solved  # start inside
    inside = Problem(make_map([[200, 200], [400, 200], [400, 400], [200, 400]]), (100, 100), (300, 300))
    assert not visibility_graph_shortest_path(inside).solved  # the whole goal ball is inside the polygon
    at_goal = visibility_graph_shortest_path(Problem(EMPTY, (100, 100), (110, 100)))
    assert at_goal.solved and at_goal.cost == 0.0


# ---------------------------------------------------------------------- lattice bound
def test_lattice_bound_hand_computed():
    res = lattice_bound(Problem(EMPTY, (100, 100), (400, 100)))
    assert res.cost == pytest.approx(270.0)  # 9 steps right: (370, 100) is on the goal circle
    assert res.info["actions"] == [2] * 9
    diag = lattice_bound(Problem(EMPTY, (100, 100), (400, 400)))
    # Lattice points within 30 px of (400, 400) are (400, 400) and its 4 axis neighbours; the cheapest
    # is (370, 400) or (400, 370): 9 diagonals and 1 straight step ...
    assert diag.info["to_inside_cost"] == pytest.approx(30 * math.sqrt(2) * 9 + 30)
    # ... but the diagonal (370, 370) → (400, 400) enters the ball 12.4 px into the move, so the path
    # to the ball's edge is the straight line.
    assert diag.cost == pytest.approx(300 * math.sqrt(2) - 30)
    assert np.hypot(*(diag.path[-1] - (400, 400))) == pytest.approx(30)
    assert diag.info["actions"] == [3] * 10


def test_lattice_bound_counts_the_entry_into_the_goal_ball_not_the_end_of_the_move():
    # Goal (385, 128): the nearest lattice point inside is (370, 130), 8 straight moves and a diagonal
    # (282.4 px); the earliest entry is 8 straight moves and the diagonal (340, 100) → (370, 130), which
    # crosses the circle at t = (4380 - sqrt(5439600)) / 3600 of its 42.4 px (hand-solved quadratic).
    prob = Problem(EMPTY, (100, 100), (385, 128))
    res = lattice_bound(prob)
    t = (4380 - math.sqrt(5439600)) / 3600
    assert res.cost == pytest.approx(240 + t * 30 * math.sqrt(2))
    assert res.info["to_inside_cost"] == pytest.approx(240 + 30 * math.sqrt(2))
    assert res.info["actions"] == [2] * 8 + [3]
    assert goal_cost(res.path, prob.goal, prob.goal_radius) == pytest.approx(res.cost)
    # A move can also cut through the edge of the ball and end outside it: (370, 100) → (400, 100)
    # passes 28 px from the centre, both ends 31.8 px away; the bound must count such an entry.
    along_row = 385 - math.sqrt(30**2 - 28**2) - 100
    assert res.cost < along_row < res.info["to_inside_cost"]


def test_lattice_bound_is_below_every_lattice_walk_to_the_ball():
    # Random lattice walks (free moves only, drawn towards the goal) on sampled worlds: the to-the-ball
    # cost of each is at least the bound, and the bound's own path reaches the ball at its cost.
    rng = np.random.default_rng(5)
    world = BatchWorld(4, WorldConfig(), seed=3)
    reached = 0
    for e in range(4):
        prob = Problem.from_world(world, e)
        res = lattice_bound(prob)
        assert res.solved
        assert goal_cost(res.path, prob.goal, prob.goal_radius) == pytest.approx(res.cost)
        assert res.cost <= res.info["to_inside_cost"] + 1e-9
        for _ in range(20):
            q, walk = prob.start.copy(), [prob.start.copy()]
            for _ in range(200):
                nxt = q + B_GAIN * ACTIONS
                free = ~geometry.segments_hit_static(
                    np.repeat(q[None], 8, axis=0),
                    nxt,
                    prob.polys,
                    prob.width,
                    prob.height,
                    prob.balls,
                    prob.planning_radius,
                )
                if not free.any():
                    break
                d = np.linalg.norm(nxt - prob.goal, axis=1)
                w = np.where(free, np.exp(-(d - d.min()) / 20.0), 0.0)
                q = nxt[rng.choice(8, p=w / w.sum())]
                walk.append(q.copy())
                if np.hypot(*(q - prob.goal)) <= prob.goal_radius:
                    break
            cost = goal_cost(np.array(walk), prob.goal, prob.goal_radius)
            if math.isfinite(cost):
                reached += 1
                assert cost >= res.cost - 1e-9
    assert reached >= 40  # most of the 80 walks get there


def test_lattice_entry_and_inside_gives_both_searches_answers_from_one():
    # One full search must return exactly what the early-stopping search to the inside and the entry
    # search return (the same paths, not just the same costs), and unreachable goals on both sides.
    world = BatchWorld(6, WorldConfig(), seed=8)
    problems = [Problem.from_world(world, e) for e in range(6)]
    problems.append(Problem(SQUARE, (100, 100), (500, 130)))
    problems.append(Problem(SQUARE, (100, 100), (300, 300)))  # the goal ball lies inside the square
    wall_to_wall = make_map([[0, 280], [600, 280], [600, 320], [0, 320]])
    problems.append(Problem(wall_to_wall, (100, 100), (100, 500)))  # no way across
    for prob in problems:
        world_args = (prob.polys, prob.width, prob.height, prob.balls, prob.planning_radius)
        both = Lattice(prob.start, *world_args).entry_and_inside(prob.goal, prob.goal_radius)
        alone = (
            lattice_shortest_path(prob.start, prob.goal, *world_args, goal_radius=prob.goal_radius, until="entry"),
            lattice_shortest_path(prob.start, prob.goal, *world_args, goal_radius=prob.goal_radius),
        )
        for one, other in zip(both, alone, strict=True):
            assert one.cost == other.cost
            assert one.actions == other.actions
            np.testing.assert_array_equal(one.points, other.points)
    assert [path.reachable for path in both] == [False, False]  # the last problem


def test_lower_bounds_order_on_sampled_environments():
    world = BatchWorld(6, WorldConfig(), seed=11)
    for e in range(6):
        prob = Problem.from_world(world, e)
        vg = visibility_graph_shortest_path(prob)
        lat = lattice_bound(prob)
        straight = max(np.hypot(*(prob.goal - prob.start)) - prob.goal_radius, 0.0)
        assert vg.solved
        assert straight - 1e-9 <= vg.cost
        if lat.solved:
            assert vg.cost <= lat.cost + 1e-9


# ---------------------------------------------------------------------- goal balls that cross a ball
def test_tangents_from_points_rounded_just_inside_the_circle_exist():
    """A crossing point of two circles computed in floats lands up to ~1e-14 px inside either: it is on the
    circle (its own tangent point), not inside it."""
    c = np.array([300.0, 300.0])
    ang = np.linspace(0.0, 2 * np.pi, 97)
    on = c + 30.0 * np.stack([np.cos(ang), np.sin(ang)], axis=1) * (1.0 - 1e-14)
    tan = circles.point_circle_tangents(on, c, 30.0)
    assert np.isfinite(tan).all()
    np.testing.assert_allclose(tan[:, 0], on, atol=1e-6)
    assert np.isnan(circles.point_circle_tangents(c[None] + [[0.0, 29.0]], c, 30.0)).all()  # truly inside


@pytest.mark.parametrize("offset", [31.0, 36.0, 41.0])
def test_bound_is_the_same_for_every_rotation_of_a_goal_ball_crossing_a_ball(offset: float):
    """The goal ball overlaps a ball (goal centre 31–41 px from the ball's): the optimum goes round the ball
    into the goal ball. Rotating the layout, or moving the ball by 1e-4 px, must not change it (a missed
    tangent from a crossing point made it up to 6 % too high)."""
    ball = np.array([300.0, 300.0])
    costs = []
    for k in range(16):
        u = np.array([math.cos(2 * math.pi * k / 16), math.sin(2 * math.pi * k / 16)])
        for shift in (0.0, 1e-4):
            pr = Problem(EMPTY, ball - 160.0 * u, ball + offset * u, [ball + shift])
            costs.append(visibility_graph_shortest_path(pr).cost)
    assert max(costs) - min(costs) < 1e-3


def _dense_shortest_path(problem: Problem, n: int, rng: np.random.Generator) -> float:
    """An upper bound on the optimum: the shortest path through n random free points and 180 points of the goal
    circle, every straight edge checked exactly (a feasible path, so never below the true optimum)."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import dijkstra

    w, h = problem.width, problem.height
    pts = rng.uniform([0, 0], [w, h], (n, 2))
    ang = np.linspace(0, 2 * np.pi, 180, endpoint=False)
    rim = problem.goal + (problem.goal_radius - 1e-7) * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    allp = np.concatenate([problem.start[None], pts, rim])
    i, j = np.triu_indices(len(allp), 1)
    blocked = geometry.segments_hit_static(allp[i], allp[j], problem.polys, w, h, problem.balls,
                                           problem.planning_radius)
    length = np.hypot(*(allp[j] - allp[i]).T)
    keep = ~blocked
    m = len(allp)
    graph = csr_matrix((length[keep], (i[keep], j[keep])), shape=(m, m))
    dist = dijkstra(graph, directed=False, indices=0)
    return float(dist[1 + n:].min())


@pytest.mark.parametrize("seed", range(6))
def test_bound_never_exceeds_a_dense_sampling_shortest_path(seed: int):
    world = BatchWorld(1, WorldConfig(map="default", n_balls=6), seeds=[4242 + seed])
    pr = Problem.from_world(world, 0)
    bound = visibility_graph_shortest_path(pr).cost
    dense = _dense_shortest_path(pr, 500, np.random.default_rng(seed))
    assert bound <= dense + 1e-6
    assert dense <= 1.10 * bound  # and the sampled path is close: the bound is not trivially low
