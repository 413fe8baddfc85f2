"""The one px ↔ LOCAL_NED transform (runtime/frames.py): axes, scale, offsets and exact round trips."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from qnav.core.frames import DEFAULT_SCALE_M_PER_PX, MapFrame

px_points = hnp.arrays(np.float64, st.tuples(st.integers(1, 20), st.just(2)), elements=st.floats(-1000, 1600))


def test_default_frame_hand_cases() -> None:
    frame = MapFrame()
    assert DEFAULT_SCALE_M_PER_PX == 0.1
    # The bottom-left corner is the NED origin; the top-left is 60 m north; the bottom-right 60 m east.
    np.testing.assert_allclose(frame.to_ned([0.0, 600.0]), [0.0, 0.0])
    np.testing.assert_allclose(frame.to_ned([0.0, 0.0]), [60.0, 0.0])
    np.testing.assert_allclose(frame.to_ned([600.0, 600.0]), [0.0, 60.0])
    np.testing.assert_allclose(frame.to_ned([100.0, 500.0]), [10.0, 10.0])


def test_axes_map_x_east_map_y_south() -> None:
    frame = MapFrame()
    base = frame.to_ned([300.0, 300.0])
    np.testing.assert_allclose(frame.to_ned([310.0, 300.0]) - base, [0.0, 1.0])  # +x → East
    np.testing.assert_allclose(frame.to_ned([300.0, 310.0]) - base, [-1.0, 0.0])  # +y → South
    # Sensor 0 points at map up (−y): North.
    np.testing.assert_allclose(frame.delta_to_ned([0.0, -1.0]), [0.1, 0.0])
    np.testing.assert_allclose(frame.delta_to_ned([1.0, 0.0]), [0.0, 0.1])


def test_for_map_offsets_and_scale() -> None:
    frame = MapFrame.for_map(400.0, scale=0.5, offset_ne=(3.0, -2.0))
    # The map's bottom-left corner (0, 400) sits at NED (3, −2).
    np.testing.assert_allclose(frame.to_ned([0.0, 400.0]), [3.0, -2.0])
    np.testing.assert_allclose(frame.to_ned([10.0, 390.0]), [8.0, 3.0])
    np.testing.assert_allclose(frame.to_px([3.0, -2.0]), [0.0, 400.0])
    assert MapFrame.for_map(600.0) == MapFrame()


@given(points=px_points, scale=st.floats(0.01, 2.0), n=st.floats(-50, 50), e=st.floats(-50, 50))
def test_round_trip(points: np.ndarray, scale: float, n: float, e: float) -> None:
    frame = MapFrame.for_map(600.0, scale=scale, offset_ne=(n, e))
    np.testing.assert_allclose(frame.to_px(frame.to_ned(points)), points, rtol=0, atol=1e-9)
    ne = points * scale
    np.testing.assert_allclose(frame.to_ned(frame.to_px(ne)), ne, rtol=0, atol=1e-9)
    np.testing.assert_allclose(frame.delta_to_px(frame.delta_to_ned(points)), points, rtol=0, atol=1e-9)


@given(a=px_points)
def test_deltas_agree_with_points(a: np.ndarray) -> None:
    frame = MapFrame.for_map(600.0, scale=0.1, offset_ne=(1.5, 2.5))
    b = a[::-1] + 7.0
    np.testing.assert_allclose(frame.to_ned(b) - frame.to_ned(a), frame.delta_to_ned(b - a), atol=1e-9)
    # Distances scale by s.
    np.testing.assert_allclose(
        np.linalg.norm(frame.to_ned(b) - frame.to_ned(a), axis=-1),
        0.1 * np.linalg.norm(b - a, axis=-1),
        atol=1e-9,
    )


def test_shapes_are_kept() -> None:
    frame = MapFrame()
    assert frame.to_ned(np.zeros((3, 4, 2))).shape == (3, 4, 2)
    assert frame.to_px(np.zeros(2)).shape == (2,)


@pytest.mark.parametrize("xy", [(0.0, 0.0), (600.0, 0.0), (123.25, 456.5)])
def test_round_trip_is_exact_for_simple_points(xy: tuple[float, float]) -> None:
    frame = MapFrame(scale=0.125)
    assert tuple(frame.to_px(frame.to_ned(xy))) == xy
