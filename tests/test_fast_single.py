"""The one-env fast path (BatchWorld._step_one, RayCaster.cast_one, the *_one contact functions, the
Python-int RNG) equals the vectorised numpy path bit for bit: compared by raw bytes, so even the sign of
a zero must agree."""

from __future__ import annotations

import numpy as np
import pytest
from qnav.core import model
from qnav.core.maps import load_map
from qnav.core.model import Outcome
from qnav.sim import geometry, raycast, rng
from qnav.sim.world import BatchWorld, StepResult, WorldConfig


def same(a: object, b: object) -> bool:
    """Equal dtype, shape and bytes (None equals only None)."""
    if a is None or b is None:
        return a is None and b is None
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def pair(cfg: WorldConfig, seed: int, autoreset: bool) -> tuple[BatchWorld, BatchWorld]:
    fast = BatchWorld(1, cfg, seed=seed, autoreset=autoreset)
    slow = BatchWorld(1, cfg, seed=seed, autoreset=autoreset)
    slow.fast_single = False
    return fast, slow


def check_state(fast: BatchWorld, slow: BatchWorld, where: str) -> None:
    for name in ("pos", "balls", "goal", "obs", "steps", "episode"):
        assert same(getattr(fast, name), getattr(slow, name)), f"{name} differs {where}"


def check_result(a: StepResult, b: StepResult, where: str) -> None:
    for name in ("obs", "reward", "terminated", "truncated", "outcome", "moved", "final_obs"):
        assert same(getattr(a, name), getattr(b, name)), f"{name} differs {where}"


def moves_for(world: BatchWorld, g: np.random.Generator) -> np.ndarray:
    """A mix of moves: random (beyond ±B, to exercise the clip), zero, towards the goal, a wall, a ball
    or a polygon vertex (so every kind of contact happens, grazes included)."""
    pos = world.pos[0]
    kind = g.integers(8)
    if kind == 0:
        return np.zeros((1, 2))
    if kind == 1:
        target = world.goal[0]
    elif kind == 2:
        target = np.array([0.0, pos[1]]) if g.random() < 0.5 else np.array([pos[0], world.map.height])
    elif kind == 3 and world.balls.shape[1]:
        target = world.balls[0, g.integers(world.balls.shape[1])]
    elif kind == 4 and world.polys.n_polygons:
        p = g.integers(world.polys.n_polygons)
        target = world.polys.starts[p, g.integers(geometry.PolygonSet.face_counts.func(world.polys)[p])]
    else:
        return g.uniform(-45.0, 45.0, size=(1, 2))
    return np.array([target - pos]) * g.choice([1.0, 0.5, 2.0])


CASES = [
    ("default", False, 0.0, True),
    ("default", True, 5.0, True),
    ("corridor", False, 5.0, False),
    ("corridor", True, 0.0, True),
]


@pytest.mark.parametrize(("map_name", "noise", "kappa", "polygon_terminal"), CASES)
@pytest.mark.parametrize("autoreset", [True, False])
def test_step_one_equals_vectorised(
    map_name: str, noise: bool, kappa: float, polygon_terminal: bool, autoreset: bool
) -> None:
    cfg = WorldConfig(
        map=map_name, n_balls=4, kappa=kappa, noise=noise, polygon_terminal=polygon_terminal, max_steps=60
    )
    fast, slow = pair(cfg, seed=7, autoreset=autoreset)
    g = np.random.default_rng(11)
    seen: set[int] = set()
    quiet = False
    for i in range(1500):
        if fast.steps[0] == 0:
            quiet = g.random() < 0.2  # an episode of small moves: it runs into the step limit
        moves = g.uniform(-1.0, 1.0, size=(1, 2)) if quiet else moves_for(fast, g)
        a, b = fast.step_moves(moves), slow.step_moves(moves)
        check_result(a, b, f"at step {i}")
        check_state(fast, slow, f"after step {i}")
        seen.add(int(a.outcome[0]))
        # Without autoreset: stay a while where the episode ended (on a wall, in contact), then reset.
        if not autoreset and (a.terminated[0] or a.truncated[0]) and g.random() < 0.3:
            fast.reset_envs(np.array([0]))
            slow.reset_envs(np.array([0]))
            check_state(fast, slow, f"after reset {i}")
    expected = {Outcome.RUNNING, Outcome.GOAL, Outcome.BALL, Outcome.WALL, Outcome.TIMEOUT}
    expected.add(Outcome.POLYGON if polygon_terminal else Outcome.POLYGON_CONTINUE)
    assert expected <= seen, f"outcomes not exercised: {expected - seen}"


def test_step_one_without_balls_and_on_boundaries() -> None:
    """No balls; starts exactly on walls, corners and polygon vertices (zero readings, ±0 arithmetic)."""
    cfg = WorldConfig(map="default", n_balls=0, noise=False, max_steps=5)
    fast, slow = pair(cfg, seed=3, autoreset=False)
    polys = fast.polys
    starts = [(0.0, 300.0), (600.0, 0.0), (0.0, 0.0), (300.0, 600.0)]
    starts += [tuple(polys.starts[p, f]) for p in range(polys.n_polygons) for f in range(3)]
    g = np.random.default_rng(5)
    for start in starts:
        for world in (fast, slow):
            world.set_episode(0, start=np.array(start))
        check_state(fast, slow, f"at start {start}")
        for i in range(6):
            moves = g.uniform(-40.0, 40.0, size=(1, 2)) if i % 2 else np.zeros((1, 2))
            check_result(fast.step_moves(moves), slow.step_moves(moves), f"from {start}, step {i}")
            check_state(fast, slow, f"from {start}, step {i}")


@pytest.mark.parametrize("map_name", ["default", "corridor"])
def test_cast_one_equals_cast_batch(map_name: str) -> None:
    world_map = load_map(map_name)
    polys = geometry.PolygonSet.from_map(world_map)
    caster = raycast.RayCaster(polys, world_map.width, world_map.height, model.SENSOR_DIRECTIONS, model.D_MAX)
    g = np.random.default_rng(1)
    origins = g.uniform(0.0, 600.0, size=(3000, 2))
    origins[:200] = np.round(origins[:200] / 50.0) * 50.0  # on grid lines: walls, shared coordinates
    origins[200:260] = polys.starts[:, :3].reshape(-1, 2)[g.integers(polys.n_polygons * 3, size=60)]
    origins[260:300, 0] = 0.0
    origins[300:340, 1] = 600.0
    for i, p in enumerate(origins):
        k = int(g.integers(0, 7))
        discs = g.uniform(0.0, 600.0, size=(1, k, 2))
        if k and i % 3 == 0:
            discs[0, 0] = p + g.uniform(-40.0, 40.0, size=2)  # a ball near or over the origin
        ref = caster.cast_batch(p[None], discs, model.BALL_RADIUS)
        assert same(caster.cast(p[None], discs, model.BALL_RADIUS), ref), f"origin {p.tolist()}"
        assert same(caster.cast(p[None]), caster.cast_batch(p[None])), f"origin {p.tolist()} without discs"


def test_contact_functions_equal_vectorised() -> None:
    world_map = load_map("default")
    polys = geometry.PolygonSet.from_map(world_map)
    g = np.random.default_rng(2)
    n = 4000
    p0 = g.uniform(0.0, 600.0, size=(n, 2))
    p0[:100] = polys.starts[:, :3].reshape(-1, 2)[g.integers(polys.n_polygons * 3, size=100)]
    p0[100:150, 1] = 0.0
    p1 = p0 + g.uniform(-45.0, 45.0, size=(n, 2))
    p1[150:250] = polys.starts[:, :3].reshape(-1, 2)[g.integers(polys.n_polygons * 3, size=100)]
    c0 = p0[:, None, :] + g.uniform(-60.0, 60.0, size=(n, 4, 2))
    c1 = c0 + g.uniform(-5.0, 5.0, size=(n, 4, 2))
    t_poly, _ = geometry.segment_polygon_contact(p0, p1, polys)
    t_wall = geometry.segment_wall_contact(p0, p1, 600.0, 600.0)
    t_disc, _ = geometry.moving_disc_contact(p0, p1, c0, c1, model.BALL_RADIUS)
    for i in range(n):
        args = (*p0[i].tolist(), *p1[i].tolist())
        assert same(geometry.segment_polygon_contact_one(*args, polys), t_poly[i]), i
        assert same(geometry.segment_wall_contact_one(*args, 600.0, 600.0), t_wall[i]), i
        got = geometry.moving_disc_contact_one(*args, c0[i].tolist(), c1[i].tolist(), model.BALL_RADIUS)
        assert same(got, t_disc[i]), i


def test_rng_one_equals_numpy() -> None:
    g = np.random.default_rng(3)
    for _ in range(500):
        key = int(g.integers(0, 2**64, dtype=np.uint64))
        parts = [int(x) for x in g.integers(0, 10**9, size=3)]
        ref = rng.derive(np.array([key], dtype=np.uint64), *parts)
        assert int(ref[0]) == rng.derive_one(key, *parts)
        assert same(np.array(rng.uniform_one(key, 9)), rng.uniform(np.array([key], dtype=np.uint64), 9)[0])


def test_normal_one_equals_numpy() -> None:
    g = np.random.default_rng(4)
    for _ in range(500):
        key = int(g.integers(0, 2**64, dtype=np.uint64))
        for n in (1, 2, 5):
            assert same(rng.normal_one(key, n), rng.normal(np.array([key], dtype=np.uint64), n))
