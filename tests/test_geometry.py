"""Exact geometry: hand-computed sensor and collision cases, brute-force cross-checks (sim/geometry.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import (
    map_doc,
    ref_point_polygon_distance,
    ref_ray_reading,
    ref_segment_polygon,
)
from qnav.core import model
from qnav.core.maps import load_map, parse_map
from qnav.sim import clearance, geometry, raycast

SQRT2 = math.sqrt(2.0)
D_MAX = model.D_MAX


def caster_for(polygons: list, width: float = 600, height: float = 600) -> raycast.RayCaster:
    m = parse_map(map_doc(polygons, width, height))
    return raycast.RayCaster(
        geometry.PolygonSet.from_map(m), m.width, m.height, model.SENSOR_DIRECTIONS, D_MAX
    )


def read(caster: raycast.RayCaster, origin, discs=None, radius: float = model.BALL_RADIUS) -> np.ndarray:
    d = None if discs is None else np.asarray(discs, dtype=np.float64).reshape(1, -1, 2)
    return caster.cast(np.array([origin], dtype=np.float64), d, radius)[0]


# ------------------------------------------------------------------------------ hand-computed sensors
SQUARE = [(300, 200), (400, 200), (400, 260), (300, 260)]


def test_nothing_in_range_reads_d_max() -> None:
    readings = read(caster_for([]), (300, 300))
    assert readings.tolist() == [D_MAX] * 8


def test_ray_hits_polygon_edge() -> None:
    # Sensor 0 points up (−y): from (350, 300) it meets the square's bottom edge y = 260 after 40 px.
    readings = read(caster_for([SQUARE]), (350, 300))
    assert readings[0] == pytest.approx(40.0, abs=1e-9)
    # Sensor 1 (north-east) from (350, 300) meets y = 260 at x = 390 < 400: 40·√2.
    assert readings[1] == pytest.approx(40 * SQRT2, abs=1e-9)
    # Sensor 7 (north-west) meets y = 260 at x = 310 > 300: 40·√2 as well.
    assert readings[7] == pytest.approx(40 * SQRT2, abs=1e-9)
    assert readings[2:7].tolist() == [D_MAX] * 5


def test_ray_hits_a_vertex_head_on() -> None:
    diamond = [(350, 200), (380, 230), (350, 260), (320, 230)]
    assert read(caster_for([diamond]), (350, 300))[0] == pytest.approx(40.0, abs=1e-9)


def test_ray_grazing_only_a_vertex_counts() -> None:
    # The north-east ray from (300, 300) passes exactly through the square's top-left corner (350, 250)
    # and nowhere else: contact is closed, so the reading is 50·√2.
    square = [(350, 250), (400, 250), (400, 300), (350, 300)]
    readings = read(caster_for([square]), (300, 300))
    assert readings[1] == pytest.approx(50 * SQRT2, abs=1e-9)
    # Shifted by 0.001 px the ray misses the corner.
    shifted = [(x + 0.001, y) for x, y in square]
    assert read(caster_for([shifted]), (300, 300))[1] == D_MAX


def test_ray_along_an_edge_line_hits_its_end() -> None:
    # The east ray from (250, 200) runs along the square's top edge line y = 200: it touches (300, 200).
    assert read(caster_for([SQUARE]), (250, 200))[2] == pytest.approx(50.0, abs=1e-9)
    # Just above the edge line it misses.
    assert read(caster_for([SQUARE]), (250, 199.999))[2] == D_MAX


def test_ray_tangent_to_a_disc_counts() -> None:
    caster = caster_for([])
    # The east ray y = 300 touches the disc centred (400, 330), r = 30, at (400, 300).
    assert read(caster, (300, 300), [(400, 330)])[2] == pytest.approx(100.0, abs=1e-6)
    assert read(caster, (300, 300), [(400, 330.001)])[2] == D_MAX
    # Head on: 100 − 30.
    assert read(caster, (300, 300), [(400, 300)])[2] == pytest.approx(70.0, abs=1e-9)
    # Behind the origin: not seen by the east ray, seen by the west one.
    r = read(caster, (300, 300), [(200, 300)])
    assert r[2] == D_MAX and r[6] == pytest.approx(70.0, abs=1e-9)


def test_ray_hits_walls() -> None:
    caster = caster_for([])
    r = read(caster, (300, 50))
    assert r[0] == pytest.approx(50.0)  # up to y = 0
    assert r[1] == pytest.approx(50 * SQRT2)  # north-east meets y = 0 at x = 350
    assert r[7] == pytest.approx(50 * SQRT2)
    r = read(caster, (40, 560))
    assert r[6] == pytest.approx(40.0)  # west to x = 0
    assert r[4] == pytest.approx(40.0)  # south to y = 600
    assert r[5] == pytest.approx(40 * SQRT2)  # south-west: both walls at once, the corner (0, 600)
    assert r[3] == pytest.approx(40 * SQRT2)  # south-east meets y = 600 first


def test_origin_inside_an_obstacle_reads_zero() -> None:
    caster = caster_for([SQUARE])
    assert read(caster, (350, 230)).tolist() == [0.0] * 8
    assert read(caster, (100, 100), [(110, 100)]).tolist() == [0.0] * 8


def test_first_hit_wins() -> None:
    # A disc in front of the square: the nearer one decides.
    caster = caster_for([SQUARE])
    assert read(caster, (350, 350), [(350, 300)])[0] == pytest.approx(20.0, abs=1e-9)
    assert read(caster, (350, 300), [(350, 100)])[0] == pytest.approx(40.0, abs=1e-9)


def test_cast_is_batched_over_origins_and_discs() -> None:
    caster = caster_for([SQUARE])
    origins = np.array([[350.0, 300.0], [300.0, 50.0], [350.0, 230.0]])
    discs = np.array([[[550.0, 550.0]], [[500.0, 500.0]], [[100.0, 100.0]]])
    batch = caster.cast(origins, discs, 30.0)
    for i in range(3):
        np.testing.assert_array_equal(batch[i], read(caster, origins[i], discs[i]))


# ------------------------------------------------------------------------ brute-force cross-checks
def _random_origins(rng: np.random.Generator, world_map, n: int) -> np.ndarray:
    """Uniform origins plus ones snapped to integers and to the polygons' vertex coordinates."""
    uniform = rng.uniform(0, 1, (n, 2)) * [world_map.width, world_map.height]
    snapped = np.round(rng.uniform(0, 1, (n // 2, 2)) * [world_map.width, world_map.height])
    verts = np.concatenate(world_map.polygons) if world_map.polygons else np.zeros((1, 2))
    on_lines = rng.uniform(0, 1, (n // 2, 2)) * [world_map.width, world_map.height]
    pick = verts[rng.integers(0, len(verts), n // 2)]
    axis = rng.integers(0, 2, n // 2)
    on_lines[np.arange(n // 2), axis] = pick[np.arange(n // 2), axis]  # on an edge line or vertex line
    # Exactly diagonal from a vertex: the 45° sensors graze it.
    diag = pick + rng.integers(-120, 121, (n // 2, 1)) * np.array([[1.0, 1.0]])
    diag2 = pick + rng.integers(-120, 121, (n // 2, 1)) * np.array([[1.0, -1.0]])
    pts = np.concatenate([uniform, snapped, on_lines, diag, diag2])
    inside = (
        (pts[:, 0] >= 0) & (pts[:, 0] <= world_map.width) & (pts[:, 1] >= 0) & (pts[:, 1] <= world_map.height)
    )
    return pts[inside]


@pytest.mark.parametrize("map_name", ["default", "corridor"])
def test_raycaster_matches_brute_force(map_name: str) -> None:
    world_map = load_map(map_name)
    polys = geometry.PolygonSet.from_map(world_map)
    caster = raycast.RayCaster(polys, world_map.width, world_map.height, model.SENSOR_DIRECTIONS, D_MAX)
    rng = np.random.default_rng(11 if map_name == "default" else 12)
    origins = _random_origins(rng, world_map, 1200)
    assert len(origins) > 2500
    k = 3
    discs = rng.uniform(0, 600, (len(origins), k, 2))
    discs[::3] = np.round(discs[::3])
    # Some discs exactly tangent to an axis ray of their origin.
    tangent = origins[1::5] + np.array([70.0, model.BALL_RADIUS])
    discs[1::5, 0] = tangent
    got = caster.cast(origins, discs, model.BALL_RADIUS)
    got_plain = caster.cast(origins)
    polygons = [[tuple(map(float, v)) for v in p] for p in world_map.polygons]
    mismatches = []
    for i, o in enumerate(origins):
        o = (float(o[0]), float(o[1]))
        ds = [tuple(map(float, c)) for c in discs[i]]
        for r, u in enumerate(model.SENSOR_DIRECTIONS):
            u = (float(u[0]), float(u[1]))
            want = ref_ray_reading(o, u, polygons, world_map.width, world_map.height, ds, model.BALL_RADIUS)
            want_plain = ref_ray_reading(o, u, polygons, world_map.width, world_map.height)
            if abs(got[i, r] - want) > 1e-6 or abs(got_plain[i, r] - want_plain) > 1e-6:
                mismatches.append((o, r, got[i, r], want, got_plain[i, r], want_plain))
    assert not mismatches, mismatches[:10]


def test_raycaster_is_independent_of_the_batch() -> None:
    """Env i's readings must not depend on how many origins are cast beside it (they once did, through a
    BLAS matmul): bit-identical one by one and in a batch, including origins on polygon boundaries."""
    world_map = load_map("default")
    polys = geometry.PolygonSet.from_map(world_map)
    caster = raycast.RayCaster(polys, 600, 600, model.SENSOR_DIRECTIONS, D_MAX)
    rng = np.random.default_rng(8)
    p0 = rng.uniform(0, 600, (300, 2))
    p1 = p0 + rng.uniform(-60, 60, (300, 2))
    t, _ = geometry.segment_polygon_contact(p0, p1, polys)
    hit = np.isfinite(t)
    on_boundary = p0[hit] + t[hit, None] * (p1[hit] - p0[hit])  # contact points, like a stopped robot
    origins = np.concatenate([p0, on_boundary])
    discs = rng.uniform(0, 600, (len(origins), 4, 2))
    batch = caster.cast(origins, discs, 30.0)
    for i in range(len(origins)):
        np.testing.assert_array_equal(caster.cast(origins[i : i + 1], discs[i : i + 1], 30.0)[0], batch[i])
    assert hit.sum() > 20


def test_raycaster_float32_is_close() -> None:
    world_map = load_map("default")
    polys = geometry.PolygonSet.from_map(world_map)
    exact = raycast.RayCaster(polys, 600, 600, model.SENSOR_DIRECTIONS, D_MAX)
    fast = raycast.RayCaster(polys, 600, 600, model.SENSOR_DIRECTIONS, D_MAX, dtype=np.float32)
    origins = np.random.default_rng(3).uniform(0, 600, (2000, 2))
    np.testing.assert_allclose(fast.cast(origins), exact.cast(origins), atol=1e-3)


# ------------------------------------------------------------------------------- swept collisions
CORNER_SQUARE = [(300, 300), (360, 300), (360, 360), (300, 360)]


def test_diagonal_step_cutting_a_corner_is_a_collision() -> None:
    """(290, 315) → (320, 285) is a 42.4 px diagonal step; both ends lie outside the square, yet the
    segment crosses its corner region: it enters at x = 300 (t = 1/3, point (300, 305))."""
    polys = geometry.PolygonSet.from_vertices([np.array(CORNER_SQUARE, dtype=float)])
    p0 = np.array([[290.0, 315.0]])
    p1 = p0 + model.B_GAIN * model.ACTIONS[4]  # action 4 = (1, −1)
    assert p1.tolist() == [[320.0, 285.0]]
    assert np.linalg.norm(p1 - p0) == pytest.approx(42.426, abs=1e-3)
    t, idx = geometry.segment_polygon_contact(p0, p1, polys)
    assert t[0] == pytest.approx(1 / 3, abs=1e-12)
    assert idx[0] == 0
    # Neither endpoint is inside: a point check alone would miss it.
    assert (clearance.point_polygon_distance(np.concatenate([p0, p1]), polys) > 0).all()
    assert geometry.segments_hit_static(p0, p1, polys, 600, 600).tolist() == [True]


def test_step_through_a_vertex_exactly_is_a_collision() -> None:
    polys = geometry.PolygonSet.from_vertices([np.array(CORNER_SQUARE, dtype=float)])
    t, _ = geometry.segment_polygon_contact(np.array([[285.0, 315.0]]), np.array([[315.0, 285.0]]), polys)
    assert t[0] == pytest.approx(0.5, abs=1e-12)
    # One px further out the same step is free.
    t, idx = geometry.segment_polygon_contact(np.array([[284.0, 315.0]]), np.array([[314.0, 285.0]]), polys)
    assert t[0] == math.inf and idx[0] == -1


def test_segment_sliding_along_an_edge_touches_it() -> None:
    polys = geometry.PolygonSet.from_vertices([np.array(CORNER_SQUARE, dtype=float)])
    t, _ = geometry.segment_polygon_contact(np.array([[270.0, 300.0]]), np.array([[310.0, 300.0]]), polys)
    assert t[0] == pytest.approx(0.75, abs=1e-12)


def test_segment_starting_inside_contacts_at_zero() -> None:
    polys = geometry.PolygonSet.from_vertices([np.array(CORNER_SQUARE, dtype=float)])
    t, idx = geometry.segment_polygon_contact(np.array([[330.0, 330.0]]), np.array([[330.0, 400.0]]), polys)
    assert (t[0], idx[0]) == (0.0, 0)


def test_segment_polygon_contact_picks_the_first_polygon() -> None:
    a = np.array([(100, 100), (120, 100), (120, 120), (100, 120)], dtype=float)
    b = np.array([(50, 100), (70, 100), (70, 120), (50, 120)], dtype=float)
    polys = geometry.PolygonSet.from_vertices([a, b])
    t, idx = geometry.segment_polygon_contact(np.array([[0.0, 110.0]]), np.array([[200.0, 110.0]]), polys)
    assert idx[0] == 1 and t[0] == pytest.approx(0.25)


def test_empty_polygon_set_is_free() -> None:
    polys = geometry.PolygonSet.from_vertices([])
    t, idx = geometry.segment_polygon_contact(np.zeros((3, 2)), np.ones((3, 2)), polys)
    assert np.isinf(t).all() and (idx == -1).all()


@pytest.mark.parametrize("map_name", ["default", "corridor"])
def test_segment_polygon_contact_matches_brute_force(map_name: str) -> None:
    world_map = load_map(map_name)
    polys = geometry.PolygonSet.from_map(world_map)
    rng = np.random.default_rng(21)
    p0 = rng.uniform(0, 600, (3000, 2))
    p0[::2] = np.round(p0[::2])
    p1 = p0 + model.B_GAIN * model.ACTIONS[rng.integers(0, 8, 3000)]
    p1[1::4] += rng.normal(0, model.NOISE_STD, (len(p1[1::4]), 2))
    t, idx = geometry.segment_polygon_contact(p0, p1, polys)
    for i in range(len(p0)):
        a, b = tuple(p0[i]), tuple(p1[i])
        per_poly = [ref_segment_polygon(a, b, [tuple(v) for v in verts]) for verts in world_map.polygons]
        want = min(per_poly)
        if math.isinf(want):
            assert math.isinf(t[i]) and idx[i] == -1, (a, b, t[i])
        else:
            assert t[i] == pytest.approx(want, abs=1e-9), (a, b)
            assert per_poly[idx[i]] == pytest.approx(want, abs=1e-9)


def test_moving_disc_contact_in_the_relative_frame() -> None:
    """Robot (100,100)→(130,100), disc (115,140)→(115,60), r = 10: both ends are clear, but at
    t = 0.5 they meet. Relative position (30t − 15, 80t − 40): |·|² = 7300 (t − ½)² = 100."""
    p0, p1 = np.array([[100.0, 100.0]]), np.array([[130.0, 100.0]])
    c0, c1 = np.array([[[115.0, 140.0]]]), np.array([[[115.0, 60.0]]])
    t, idx = geometry.moving_disc_contact(p0, p1, c0, c1, 10.0)
    assert t[0] == pytest.approx(0.5 - math.sqrt(100 / 7300), abs=1e-12)
    assert idx[0] == 0
    # Checking only the end positions misses it.
    assert np.linalg.norm(p1 - c1[:, 0]) > 10 and np.linalg.norm(p0 - c0[:, 0]) > 10


def test_moving_disc_cases() -> None:
    p = np.array([[100.0, 100.0]])
    # A disc approaching a resting robot: contact when its centre reaches x = 130 (t = 70/80).
    t, _ = geometry.moving_disc_contact(
        p, p, np.array([[[200.0, 100.0]]]), np.array([[[120.0, 100.0]]]), 30.0
    )
    assert t[0] == pytest.approx(0.875)
    # ... that stops short of it (would touch at t = 1.4).
    t, idx = geometry.moving_disc_contact(
        p, p, np.array([[[200.0, 100.0]]]), np.array([[[150.0, 100.0]]]), 30.0
    )
    assert t[0] == math.inf and idx[0] == -1
    # A tangent pass counts (closed contact).
    t, _ = geometry.moving_disc_contact(
        np.array([[100.0, 70.0]]),
        np.array([[200.0, 70.0]]),
        np.array([[[150.0, 100.0]]]),
        np.array([[[150.0, 100.0]]]),
        30.0,
    )
    assert t[0] == pytest.approx(0.5, abs=1e-6)
    # Starting inside is contact at 0; the nearest of several discs is reported.
    c = np.array([[[300.0, 300.0], [110.0, 100.0]]])
    t, idx = geometry.moving_disc_contact(p, p + 1, c, c, 30.0)
    assert (t[0], idx[0]) == (0.0, 1)
    # No discs at all.
    t, idx = geometry.moving_disc_contact(p, p + 1, np.zeros((1, 0, 2)), np.zeros((1, 0, 2)), 30.0)
    assert t[0] == math.inf and idx[0] == -1


def test_segment_wall_contact() -> None:
    p0 = np.array([[300.0, 590.0], [300.0, 300.0], [10.0, 10.0], [300.0, 580.0], [0.0, 300.0]])
    p1 = np.array([[300.0, 620.0], [330.0, 330.0], [-20.0, -20.0], [300.0, 600.0], [30.0, 300.0]])
    t = geometry.segment_wall_contact(p0, p1, 600.0, 600.0)
    assert t[0] == pytest.approx(1 / 3)
    assert t[1] == math.inf
    assert t[2] == pytest.approx(1 / 3)  # the corner
    assert t[3] == pytest.approx(1.0)  # ending on the wall touches it
    assert t[4] == 0.0  # starting on the wall


# ----------------------------------------------------------------------------------- distances
def test_polygon_set_normals_are_outward_for_either_orientation() -> None:
    ccw = np.array(CORNER_SQUARE, dtype=float)
    a = geometry.PolygonSet.from_vertices([ccw])
    b = geometry.PolygonSet.from_vertices([ccw[::-1]])
    for ps in (a, b):
        np.testing.assert_allclose(np.linalg.norm(ps.normals[0], axis=1), 1.0)
        centre = np.array([330.0, 330.0])
        assert (ps.normals[0] @ centre < ps.offsets[0]).all()
        far = centre + 100 * ps.normals[0]
        assert (np.einsum("fk,fk->f", far, ps.normals[0]) > ps.offsets[0]).all()


def test_point_polygon_distance_hand_cases() -> None:
    polys = geometry.PolygonSet.from_vertices([np.array(CORNER_SQUARE, dtype=float)])
    pts = np.array([[330.0, 330.0], [330.0, 290.0], [290.0, 290.0], [300.0, 330.0], [363.0, 364.0]])
    d = clearance.point_polygon_distance(pts, polys)[:, 0]
    np.testing.assert_allclose(d, [0.0, 10.0, 10 * SQRT2, 0.0, 5.0])


@pytest.mark.parametrize("map_name", ["default", "corridor"])
def test_distances_match_brute_force(map_name: str) -> None:
    world_map = load_map(map_name)
    polys = geometry.PolygonSet.from_map(world_map)
    pts = np.random.default_rng(4).uniform(-5, 605, (1500, 2))
    d = clearance.point_polygon_distance(pts, polys)
    for i, p in enumerate(pts):
        for j, verts in enumerate(world_map.polygons):
            assert d[i, j] == pytest.approx(
                ref_point_polygon_distance(tuple(p), [tuple(v) for v in verts]), abs=1e-9
            )
    wall = np.minimum(np.minimum(pts[:, 0], 600 - pts[:, 0]), np.minimum(pts[:, 1], 600 - pts[:, 1]))
    np.testing.assert_allclose(
        clearance.static_clearance(pts, polys, 600, 600), np.minimum(wall, d.min(axis=1))
    )


@pytest.mark.parametrize("margin", [5.0, 22.0, 60.0])
def test_clearance_queries_agree(margin: float) -> None:
    """ClearanceGrid.clear answers exactly ``static_clearance ≥ margin``."""
    world_map = load_map("default")
    polys = geometry.PolygonSet.from_map(world_map)
    rng = np.random.default_rng(int(margin))
    pts = rng.uniform(0, 600, (20_000, 2))
    want = clearance.static_clearance(pts, polys, 600, 600) >= margin
    grid = clearance.ClearanceGrid(polys, 600, 600)
    assert np.array_equal(grid.clear(pts, margin), want)
    # Points on the margin's level set (outward from every edge midpoint): the answers may only differ
    # where the clearance is within rounding (1e-9 px) of the margin.
    starts, ends, normals = (
        polys.starts.reshape(-1, 2),
        polys.ends.reshape(-1, 2),
        polys.normals.reshape(-1, 2),
    )
    real = np.linalg.norm(ends - starts, axis=1) > 0
    level = (
        0.5 * (starts + ends)[real]
        + (margin + rng.uniform(-1e-6, 1e-6, (int(real.sum()), 1))) * normals[real]
    )
    gap = clearance.static_clearance(level, polys, 600, 600)
    decided = np.abs(gap - margin) > 1e-9
    want = gap >= margin
    assert np.array_equal(grid.clear(level, margin)[decided], want[decided])


@pytest.mark.parametrize("map_name", ["default", "corridor"])
def test_clear_exact_culled_path_equals_the_plain_one(map_name: str, monkeypatch) -> None:
    """The large-batch path of ClearanceGrid.clear_exact (pairs culled by face distance) gives the same
    answers bit for bit as the plain one, also for points within rounding of the margin."""
    world_map = load_map(map_name)
    polys = geometry.PolygonSet.from_map(world_map)
    grid = clearance.ClearanceGrid(polys, 600, 600)
    rng = np.random.default_rng(3)
    verts = polys.starts.reshape(-1, 2)
    mid = 0.5 * (polys.starts + polys.ends).reshape(-1, 2)
    nrm = polys.normals.reshape(-1, 2)
    pts = [rng.uniform(-5, 605, (5000, 2))]
    pts += [verts[rng.integers(0, len(verts), 2000)] + rng.normal(0, s, (2000, 2)) for s in (1e-9, 1e-3, 1, 20)]
    for margin in (5.0, 22.0, 60.0):
        pts += [mid + (margin + e) * nrm for e in (0.0, 1e-12, -1e-12, 1e-9, -1e-9)]
    pts = np.concatenate(pts)
    for margin in (0.5, 5.0, 22.0, 60.0, 300.0):
        monkeypatch.setattr(clearance, "_CULL_POINTS", 10**9)
        plain = grid.clear_exact(pts, margin)
        monkeypatch.setattr(clearance, "_CULL_POINTS", 1)
        assert np.array_equal(grid.clear_exact(pts, margin), plain)


@pytest.mark.parametrize("margin", [5.0, 20.0, 60.0])
def test_clearance_is_closed_at_exact_distances(margin: float) -> None:
    """Axis-aligned corridor walls and 3-4-5 offsets from a corner give exactly representable distances:
    a point at exactly ``margin`` is clear, one a hair closer is not."""
    world_map = load_map("corridor")
    polys = geometry.PolygonSet.from_map(world_map)
    k = margin / 5.0
    # Below the upper wall's bottom edge y = 215; diagonal off its corner (440, 215); left of x = 160.
    exact = np.array([[100.0, 215.0 + margin], [440.0 + 3 * k, 215.0 + 4 * k], [160.0 - margin, 400.0]])
    closer = exact + np.array([[0.0, -1e-7], [-1e-7, 0.0], [1e-7, 0.0]])
    np.testing.assert_array_equal(clearance.static_clearance(exact, polys, 600, 600), margin)
    grid = clearance.ClearanceGrid(polys, 600, 600)
    for query in (
        lambda x: clearance.static_clearance(x, polys, 600, 600) >= margin,
        lambda x: grid.clear(x, margin),
    ):
        assert query(exact).tolist() == [True] * 3
        assert query(closer).tolist() == [False] * 3


@pytest.mark.parametrize("margin", [5.0, 22.0, 60.0])
def test_clearance_grid_sampling(margin: float) -> None:
    """ClearanceGrid.sample covers the free space (every clear point lies in a sampled cell),
    sample_classified's statuses agree with classify, and clear_exact with static_clearance."""
    world_map = load_map("default")
    polys = geometry.PolygonSet.from_map(world_map)
    grid = clearance.ClearanceGrid(polys, 600, 600)
    u = np.random.default_rng(int(margin)).uniform(0, 1, (20_000, 2))
    pts, status = grid.sample_classified(u, margin)
    assert np.array_equal(status, grid.classify(pts, margin))
    assert (status != grid.BLOCKED).all()
    assert np.array_equal(grid.sample(u, margin), pts)
    truth = clearance.static_clearance(pts, polys, 600, 600) >= margin
    assert np.array_equal(grid.clear_exact(pts, margin), truth)
    assert np.array_equal(grid.clear(pts, margin), truth)
    assert truth.mean() > 0.5  # most candidates are usable
    # Every clear point of the arena lies in a cell sample() can return.
    probe = np.random.default_rng(1).uniform(0, 600, (20_000, 2))
    clear = clearance.static_clearance(probe, polys, 600, 600) >= margin
    assert (grid.classify(probe[clear], margin) != grid.BLOCKED).all()


def test_clearance_grid_without_free_cells() -> None:
    polys = geometry.PolygonSet.from_vertices(
        [np.array([(0, 0), (600, 0), (600, 590), (0, 590)], dtype=float)]
    )
    grid = clearance.ClearanceGrid(polys, 600, 600)
    pts, status = grid.sample_classified(np.full((5, 2), 0.5), 60.0)
    assert (status == grid.BLOCKED).all() and not grid.clear(pts, 60.0).any()


def test_segments_hit_static_combines_everything() -> None:
    polys = geometry.PolygonSet.from_vertices([np.array(CORNER_SQUARE, dtype=float)])
    p0 = np.array([[290.0, 315.0], [100.0, 100.0], [100.0, 590.0], [100.0, 100.0]])
    p1 = np.array([[320.0, 285.0], [130.0, 100.0], [100.0, 620.0], [100.0, 130.0]])
    discs = np.array([[160.0, 100.0]])
    hit = geometry.segments_hit_static(p0, p1, polys, 600, 600, discs, 30.0)
    assert hit.tolist() == [True, True, True, False]
    assert geometry.segments_hit_static(p0, p1, polys, 600, 600).tolist() == [True, False, True, False]
