"""Risk of a path under the Gaussian noise model: the bound against Monte-Carlo, and the risk budget."""

from __future__ import annotations

import numpy as np
import pytest
from qnav.core import model
from qnav.core.maps import load_map, parse_map
from qnav.planners import (
    CCRRTStar,
    NoiseModel,
    Problem,
    RiskModel,
    RobustFMTStar,
    Termination,
    monte_carlo_risk,
    path_risk,
    steps_risk,
)
from qnav.planners.risk import execution_points, path_clock, step_clock
from qnav.planners.rollout import LatticePolicy, policy_rollouts
from qnav.sim.world import WorldConfig
from scipy.special import ndtr

EMPTY = load_map("empty")


def mc_tolerance(mc, p: np.ndarray) -> np.ndarray:
    """Four standard errors of a Monte-Carlo frequency (plus a floor for p ≈ 0)."""
    return 4 * mc.standard_error(p) + 2.0 / mc.n_samples


def test_covariance_propagation_is_the_paper_recurrence():
    cov = NoiseModel().covariances(4)
    assert np.allclose(cov[0], 0)
    for t in range(5):
        assert np.allclose(cov[t], t * model.NOISE_VARIANCE * np.eye(2))
    rotating = NoiseModel(a_matrix=((0.0, -1.0), (1.0, 0.0)), variance=2.0)
    c = rotating.covariances(2)
    a = rotating.a
    assert np.allclose(c[2], a @ (2.0 * np.eye(2)) @ a.T + 2.0 * np.eye(2))


def test_execution_points_follow_the_step_clock():
    path = np.array([[0.0, 0.0], [90.0, 0.0], [90.0, 45.0]])
    pts = execution_points(path, 30.0)
    assert path_clock(path, 30.0)[-1] == pytest.approx(4.5)
    assert len(pts) == 6  # start + ⌈4.5⌉ steps
    assert np.allclose(pts[:4], [[0, 0], [30, 0], [60, 0], [90, 0]])
    assert np.allclose(pts[4], [90, 30]) and np.allclose(pts[5], [90, 45])
    assert (np.abs(np.diff(pts, axis=0)).max(axis=1) <= 30 + 1e-9).all()
    # Cutting a segment into pieces does not change the clock.
    fine = np.linspace([0.0, 0.0], [90.0, 90.0], 13)
    assert path_clock(fine, 30.0)[-1] == pytest.approx(step_clock(fine[0], fine[-1], 30.0))


def test_single_wall_bound_is_exact():
    """Along x = 12 px only the left wall matters: the bound is the exact probability Φ(−12/σ_t)."""
    problem = Problem(EMPTY, (12, 100), (12, 500), noise=NoiseModel())
    points = np.stack([np.full(11, 12.0), np.linspace(100, 400, 11)], axis=1)
    rep = steps_risk(problem, points)
    t = np.arange(11)
    expected = np.where(t > 0, ndtr(-12.0 / np.sqrt(5.0 * np.maximum(t, 1))), 0.0)
    assert np.allclose(rep.per_step, expected, rtol=1e-6, atol=1e-12)
    mc = monte_carlo_risk(problem, points, n_samples=40000, seed=1)
    assert np.all(np.abs(mc.per_step - rep.per_step) <= mc_tolerance(mc, rep.per_step))
    assert rep.maximum == pytest.approx(expected.max())
    assert rep.accumulated == pytest.approx(expected.sum())


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_bound_dominates_monte_carlo_near_polygons_balls_and_walls(seed: int):
    rng = np.random.default_rng(seed)
    world_map = load_map("default")
    balls = [(300.0, 300.0), (520.0, 520.0)]
    # A wiggly path that passes close to polygons, a ball and the walls.
    waypoints = np.array(
        [
            [20, 30],
            [95, 85],
            [225, 230],
            [255, 300],
            [300, 258],
            [340, 350],
            [495, 392],
            [560, 560],
            [585, 585],
        ],
        dtype=np.float64,
    )
    waypoints += rng.normal(0, 3, waypoints.shape)
    problem = Problem(world_map, waypoints[0], waypoints[-1], balls=balls, noise=NoiseModel())
    points = execution_points(waypoints, model.B_GAIN)
    rep = steps_risk(problem, points)
    mc = monte_carlo_risk(problem, points, n_samples=20000, seed=seed + 10)
    assert rep.maximum > 0.01  # the path really is risky somewhere
    assert np.all(mc.per_step <= rep.per_step + mc_tolerance(mc, rep.per_step))
    # The accumulated risk bounds the probability of any collision (union over steps).
    assert mc.any_collision <= rep.accumulated + 4 * mc.standard_error(mc.any_collision)


def test_general_covariance_path_matches_the_fast_path():
    problem = Problem(load_map("default"), (50, 50), (500, 500), balls=[(300, 300)], noise=NoiseModel())
    risk = RiskModel(problem)
    pts = np.random.default_rng(3).random((200, 2)) * 600
    steps = np.random.default_rng(4).integers(1, 40, 200)
    assert np.allclose(risk.risk_at_steps(pts, steps), risk.point_risk(pts, risk.covariances(steps)))


@pytest.mark.parametrize("planner", ["CC-RRT*", "Robust-FMT*"])
def test_chance_constrained_paths_satisfy_their_budget_monte_carlo(planner: str):
    gap = parse_map(
        {
            "name": "gap",
            "arena": {"width": 600, "height": 600},
            "polygons": [
                {"vertices": [[250, 60], [350, 60], [350, 270], [250, 270]]},
                {"vertices": [[250, 330], [350, 330], [350, 540], [250, 540]]},
            ],
        }
    )
    budget = 0.02
    problem = Problem(gap, (60, 300), (540, 300), balls=[(450, 420)], noise=NoiseModel(), risk_budget=budget)
    if planner == "CC-RRT*":
        res = CCRRTStar(seed=4).setup(problem).solve(Termination(iterations=2500))
    else:
        res = RobustFMTStar(seed=4, n_samples=2500).setup(problem).solve(Termination(iterations=10**9))
    assert res.solved
    points = execution_points(res.path, model.B_GAIN)
    rep = steps_risk(problem, points)
    assert rep.maximum <= budget + 1e-12
    mc = monte_carlo_risk(problem, points, n_samples=30000, seed=9)
    assert np.all(mc.per_step <= budget + mc_tolerance(mc, np.full_like(mc.per_step, budget)))


@pytest.mark.parametrize(("env", "trial"), [(47, 38), (27, 6), (34, 10)])
def test_cc_rrt_rewiring_keeps_the_subtree_within_budget(env: int, trial: int):
    # Trials of the full tables run whose CC-RRT* path broke the 0.05 budget (0.42, 0.36, 0.34) before
    # rewires re-checked the subtree: lowering a node's clock by a fraction of a step had moved the
    # execution steps of the edges below it onto points next to an obstacle.
    from qnav.bench.tables import TablesConfig, sample_environments

    cfg = TablesConfig(envs=env + 1, trials=trial + 1)
    e = sample_environments(cfg)[env]
    problem = Problem(cfg.map, e["start"], e["goal"], e["balls"], noise=NoiseModel(), risk_budget=cfg.risk_budget)
    res = CCRRTStar(seed=cfg.trial_seed(env, trial)).setup(problem).solve(Termination(iterations=cfg.cc_iterations))
    assert res.solved
    assert path_risk(problem, res.path).maximum <= cfg.risk_budget + 1e-12


def test_dqn_executed_path_risk_uses_its_own_steps():
    cfg = WorldConfig(map="default", noise=True, n_balls=2)
    policy = LatticePolicy("default")
    ep = policy_rollouts(
        policy.act,
        cfg,
        np.array([60.0, 560.0]),
        np.array([540.0, 60.0]),
        np.array([[300.0, 80.0], [80.0, 300.0]]),
        seeds=[5],
    )[0]
    problem = Problem("default", ep.points[0], ep.goal, balls=[[300.0, 80.0], [80.0, 300.0]], noise=NoiseModel())
    rep = steps_risk(problem, ep.points)
    assert rep.n_steps == ep.steps
    assert rep.per_step[0] == 0.0
    assert rep.maximum <= rep.accumulated
    # The same numbers as a direct evaluation of each step with Σ[t] = 5 t I.
    direct = RiskModel(problem).point_risk(ep.points, NoiseModel().covariances(ep.steps))
    assert np.allclose(rep.per_step, direct)
    assert path_risk(problem, ep.points).maximum >= 0.0
