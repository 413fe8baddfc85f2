"""The paper's constants and the dynamics they define (docs/model.md): action table, B, P_w, ball steps."""

from __future__ import annotations

import math

import numpy as np
import pytest
from qnav.core import model
from qnav.core.model import Outcome
from qnav.sim.world import BatchWorld, WorldConfig
from scipy import stats

SQRT_HALF = math.sqrt(0.5)


def test_action_table_is_the_papers_order() -> None:
    expected = [(0, 1), (0, -1), (1, 0), (1, 1), (1, -1), (-1, 0), (-1, 1), (-1, -1)]
    assert model.N_ACTIONS == 8
    assert model.ACTIONS.shape == (8, 2)
    assert [tuple(int(c) for c in row) for row in model.ACTIONS] == expected


def test_input_matrix_and_step_lengths() -> None:
    assert model.B_GAIN == 30.0
    lengths = np.linalg.norm(model.B_GAIN * model.ACTIONS, axis=1)
    # Axis moves are 30 px; diagonals are NOT normalised: 30·√2 ≈ 42.43 px.
    assert lengths.tolist() == pytest.approx(
        [30, 30, 30, 42.42640687, 42.42640687, 30, 42.42640687, 42.42640687]
    )
    assert pytest.approx(42.42640687119285) == model.ACTION_REACH


def test_noise_covariance_constant() -> None:
    assert model.NOISE_VARIANCE == 5.0
    assert pytest.approx(2.2360679775) == model.NOISE_STD


def test_ball_directions_are_the_unit_action_directions() -> None:
    d = model.BALL_DIRECTIONS
    assert d.shape == (8, 2)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, rtol=0, atol=1e-15)
    expected = [
        (0, 1),
        (0, -1),
        (1, 0),
        (SQRT_HALF, SQRT_HALF),
        (SQRT_HALF, -SQRT_HALF),
        (-1, 0),
        (-SQRT_HALF, SQRT_HALF),
        (-SQRT_HALF, -SQRT_HALF),
    ]
    np.testing.assert_allclose(d, expected, rtol=0, atol=1e-15)


def test_sensor_bearings_clockwise_from_map_up() -> None:
    assert model.N_SENSORS == 8
    assert model.SENSOR_BEARINGS_DEG.tolist() == [0, 45, 90, 135, 180, 225, 270, 315]
    # Map px have y down: up is −y, east is +x, south is +y, west is −x.
    expected = [
        (0, -1),
        (SQRT_HALF, -SQRT_HALF),
        (1, 0),
        (SQRT_HALF, SQRT_HALF),
        (0, 1),
        (-SQRT_HALF, SQRT_HALF),
        (-1, 0),
        (-SQRT_HALF, -SQRT_HALF),
    ]
    np.testing.assert_allclose(model.SENSOR_DIRECTIONS, expected, rtol=0, atol=1e-15)
    # The axis-aligned sensors are exactly axis-aligned (parallel-face cases depend on it).
    for i in (0, 2, 4, 6):
        assert np.count_nonzero(model.SENSOR_DIRECTIONS[i]) == 1


def test_reward_and_sizes() -> None:
    assert (model.REWARD_GOAL, model.REWARD_STEP, model.REWARD_COLLISION) == (10.0, -0.01, -10.0)
    assert model.D_MAX == 150.0
    assert model.MAX_BALLS == 6
    # Every goal must be reachable on the 30-px lattice: r_goal ≥ 15·√2.
    assert 15 * math.sqrt(2) <= model.GOAL_RADIUS
    assert 15 * math.sqrt(2) < model.GOAL_CLEARANCE


def test_outcome_values_are_stable() -> None:
    assert {o.name: int(o) for o in Outcome} == {
        "RUNNING": 0,
        "GOAL": 1,
        "BALL": 2,
        "POLYGON": 3,
        "WALL": 4,
        "TIMEOUT": 5,
        "POLYGON_CONTINUE": 6,
    }
    assert [o for o in Outcome if o.is_collision] == [Outcome.BALL, Outcome.POLYGON, Outcome.WALL]


def _centre_world(n: int, noise: bool, seed: int = 0) -> BatchWorld:
    """Robots that can never collide nor reach the goal in one step: empty map, no balls, centred."""
    cfg = WorldConfig(map="empty", n_balls=0, noise=noise, max_steps=10_000)
    return BatchWorld(n, cfg, seed=seed, autoreset=False)


@pytest.mark.parametrize("action", range(8))
def test_noise_free_step_is_q_plus_b_a(action: int) -> None:
    world = _centre_world(3, noise=False)
    world.pos[:] = (300.0, 300.0)
    world.goal[:] = (30.0, 30.0)
    result = world.step(np.full(3, action))
    expected = np.array([300.0, 300.0]) + 30.0 * np.array(model.ACTIONS[action])
    assert (world.pos == expected).all()
    assert (result.outcome == Outcome.RUNNING).all()
    np.testing.assert_allclose(result.moved, 30.0 * np.hypot(*model.ACTIONS[action]))


def test_noise_covariance_matches_p_w() -> None:
    """Empirical covariance of w over 32 768 steps is within 5 % of P_w = 5 I; its mean is ~0."""
    n, steps = 4096, 8
    world = _centre_world(n, noise=True, seed=2024)
    draws = np.random.default_rng(7)
    samples = []
    for _ in range(steps):
        world.pos[:] = (300.0, 300.0)
        world.goal[:] = (30.0, 30.0)
        actions = draws.integers(0, 8, n)
        result = world.step(actions)
        assert (result.outcome == Outcome.RUNNING).all()
        samples.append(world.pos - 300.0 - 30.0 * model.ACTIONS[actions])
    w = np.concatenate(samples)
    assert len(w) >= 20_000
    cov = np.cov(w.T)
    assert np.all(np.abs(np.diag(cov) - 5.0) <= 0.05 * 5.0), cov
    assert abs(cov[0, 1]) <= 0.05 * 5.0, cov
    assert np.all(np.abs(w.mean(axis=0)) < 0.05)
    # Gaussian, not e.g. uniform: kurtosis ≈ 3.
    kurt = stats.kurtosis(w, axis=0, fisher=False)
    assert np.all(np.abs(kurt - 3.0) < 0.15), kurt


def test_noise_off_is_exact() -> None:
    world = _centre_world(64, noise=False)
    world.pos[:] = (300.0, 300.0)
    world.goal[:] = (30.0, 30.0)
    actions = np.arange(64) % 8
    world.step(actions)
    assert (world.pos == 300.0 + 30.0 * model.ACTIONS[actions]).all()


def test_ball_steps_are_uniform_over_the_8_directions() -> None:
    """Chi-square on 61 440 ball steps (fixed seed): every direction equally likely, each exactly κ·u."""
    kappa = 5.0
    cfg = WorldConfig(map="empty", n_balls=6, kappa=kappa, max_steps=10_000)
    world = BatchWorld(512, cfg, seed=99, autoreset=False)
    start = world.balls.copy()  # ≥ r + 30 px from every wall: a 5 px step never reflects
    steps = kappa * model.BALL_DIRECTIONS
    counts = np.zeros(8, dtype=np.int64)
    for _ in range(20):
        world.balls[:] = start
        world.step(np.zeros(512, dtype=np.int64))
        delta = (world.balls - start).reshape(-1, 2)
        # Each displacement is exactly one of the 8 vectors κ·u.
        match = np.all(np.abs(delta[:, None, :] - steps[None]) < 1e-12, axis=-1)
        assert (match.sum(axis=1) == 1).all()
        counts += match.sum(axis=0)
    assert counts.sum() == 512 * 6 * 20
    assert stats.chisquare(counts).pvalue > 1e-3, counts


def test_ball_reflects_at_walls() -> None:
    """A centre pushed beyond [r, W − r] is mirrored back: c' = 2·r − (c + κu) at the low wall."""
    r, kappa = model.BALL_RADIUS, 5.0
    cfg = WorldConfig(map="empty", n_balls=1, kappa=kappa, max_steps=10_000)
    world = BatchWorld(256, cfg, seed=5, autoreset=False)
    world.pos[:] = (300.0, 300.0)
    world.goal[:] = (30.0, 30.0)
    corners = np.array([[r + 1.0, r + 2.0], [600 - r - 1.0, 600 - r - 2.0]])
    world.balls[:, 0] = corners[np.arange(256) % 2]
    direction = world.ball_directions()[:, 0]
    before = world.balls[:, 0].copy()
    world.step(np.zeros(256, dtype=np.int64))
    after = world.balls[:, 0]
    for i in range(256):
        ux, uy = model.BALL_DIRECTIONS[direction[i]]
        for k, u in ((0, ux), (1, uy)):
            c = before[i, k] + kappa * u
            if c < r:
                c = 2 * r - c
            elif c > 600 - r:
                c = 2 * (600 - r) - c
            assert after[i, k] == pytest.approx(c, abs=1e-12)
    assert (after >= r).all() and (after <= 600 - r).all()
    # Both walls of both axes were actually exercised.
    assert {int(d) for d in direction} == set(range(8))


def test_balls_stay_inside_over_a_long_run() -> None:
    cfg = WorldConfig(map="empty", n_balls=6, kappa=10.0, max_steps=10_000)
    world = BatchWorld(64, cfg, seed=3, autoreset=False)
    for _ in range(300):  # with autoreset off, collisions of the robot do not disturb the balls
        world.step(np.zeros(64, dtype=np.int64))
        assert (world.balls >= model.BALL_RADIUS).all()
        assert (world.balls <= 600 - model.BALL_RADIUS).all()


def test_static_balls_with_kappa_zero() -> None:
    cfg = WorldConfig(map="empty", n_balls=4, kappa=0.0, max_steps=10_000)
    world = BatchWorld(16, cfg, seed=1, autoreset=False)
    before = world.balls.copy()
    for _ in range(5):
        world.step(np.zeros(16, dtype=np.int64))
    assert (world.balls == before).all()
