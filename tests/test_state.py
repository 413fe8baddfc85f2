"""The one state builder (runtime/state.py): layout, padding, nearest-6 ordering, masks (hypothesis)."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from qnav.core import state

coord = st.floats(min_value=0.0, max_value=600.0, allow_nan=False, width=32)
#: A coarse grid makes equal distances (ties) common.
grid_coord = st.integers(min_value=0, max_value=6).map(lambda i: 100.0 * i)


def reference_slots(robot, obstacles, valid=None) -> list[tuple[float, float]]:
    """The contract, spelled out: real obstacles by squared distance, stable on ties, first 6, then pads."""
    rx, ry = float(robot[0]), float(robot[1])
    rows = [j for j in range(len(obstacles)) if valid is None or valid[j]]

    def d2(j: int) -> float:
        dx, dy = float(obstacles[j][0]) - rx, float(obstacles[j][1]) - ry
        return dx * dx + dy * dy

    chosen = sorted(rows, key=d2)[: state.N_OBSTACLE_SLOTS]  # Python's sort is stable
    slots = [(float(obstacles[j][0]), float(obstacles[j][1])) for j in chosen]
    return slots + [state.PAD_POINT] * (state.N_OBSTACLE_SLOTS - len(slots))


def test_layout_constants() -> None:
    assert state.STATE_DIM == 24 == 2 + 8 + 12 + 2
    assert (
        slice(0, 2),
        slice(2, 10),
        slice(10, 22),
        slice(22, 24),
    ) == (state.ROBOT, state.RANGES, state.OBSTACLES, state.GOAL)
    # The pad point is outside the arena.
    assert all(c < 0 for c in state.PAD_POINT)


def test_hand_example() -> None:
    robot = np.array([100.0, 100.0])
    ranges = np.arange(8, dtype=np.float64) * 10
    obstacles = np.array([[400.0, 100.0], [110.0, 100.0], [100.0, 300.0]])
    s = state.build_state(robot, ranges, obstacles, np.array([500.0, 550.0]))
    assert s.dtype == np.float32 and s.shape == (24,)
    assert s.tolist() == [
        100,
        100,
        0,
        10,
        20,
        30,
        40,
        50,
        60,
        70,
        110,
        100,
        100,
        300,
        400,
        100,
        -100,
        -100,
        -100,
        -100,
        -100,
        -100,
        500,
        550,
    ]


@given(
    k=st.integers(min_value=0, max_value=12),
    data=st.data(),
)
def test_any_k_pads_and_orders_nearest_first(k: int, data: st.DataObject) -> None:
    robot = data.draw(hnp.arrays(np.float64, 2, elements=coord))
    ranges = data.draw(hnp.arrays(np.float64, 8, elements=st.floats(0, 150, width=32)))
    goal = data.draw(hnp.arrays(np.float64, 2, elements=coord))
    elements = data.draw(st.sampled_from([coord, grid_coord]))
    obstacles = data.draw(hnp.arrays(np.float64, (k, 2), elements=elements))
    s = state.build_state(robot, ranges, obstacles, goal)
    assert s.shape == (24,) and s.dtype == np.float32
    np.testing.assert_array_equal(s[state.ROBOT], robot.astype(np.float32))
    np.testing.assert_array_equal(s[state.RANGES], ranges.astype(np.float32))
    np.testing.assert_array_equal(s[state.GOAL], goal.astype(np.float32))
    want = np.array(reference_slots(robot, obstacles), dtype=np.float32).reshape(-1)
    np.testing.assert_array_equal(s[state.OBSTACLES], want)
    n_pad = max(0, state.N_OBSTACLE_SLOTS - k)
    slots = s[state.OBSTACLES].reshape(6, 2)
    assert (slots[6 - n_pad :] == np.float32(state.PAD_POINT)).all()
    # Distances of the real slots never decrease.
    real = slots[: 6 - n_pad].astype(np.float64)
    d = np.linalg.norm(real - robot, axis=1)
    assert (np.diff(d) >= -1e-3).all()


@given(
    k=st.integers(min_value=0, max_value=10),
    data=st.data(),
)
def test_valid_mask_drops_rows(k: int, data: st.DataObject) -> None:
    robot = data.draw(hnp.arrays(np.float64, 2, elements=coord))
    obstacles = data.draw(hnp.arrays(np.float64, (k, 2), elements=st.sampled_from([0.0, 50.0, 300.0, 599.0])))
    valid = data.draw(hnp.arrays(np.bool_, k))
    ranges, goal = np.full(8, 150.0), np.array([1.0, 2.0])
    masked = state.build_state(robot, ranges, obstacles, goal, valid=valid)
    dropped = state.build_state(robot, ranges, obstacles[valid], goal)
    np.testing.assert_array_equal(masked, dropped)
    want = np.array(reference_slots(robot, obstacles, valid), dtype=np.float32).reshape(-1)
    np.testing.assert_array_equal(masked[state.OBSTACLES], want)


@given(
    n=st.integers(min_value=1, max_value=6),
    k=st.integers(min_value=0, max_value=9),
    data=st.data(),
)
def test_batch_rows_equal_single_states(n: int, k: int, data: st.DataObject) -> None:
    robot = data.draw(hnp.arrays(np.float64, (n, 2), elements=coord))
    ranges = data.draw(hnp.arrays(np.float64, (n, 8), elements=st.floats(0, 150, width=32)))
    obstacles = data.draw(hnp.arrays(np.float64, (n, k, 2), elements=grid_coord))
    goal = data.draw(hnp.arrays(np.float64, (n, 2), elements=coord))
    valid = data.draw(hnp.arrays(np.bool_, (n, k)))
    batch = state.build_states(robot, ranges, obstacles, goal, valid=valid)
    assert batch.shape == (n, 24) and batch.dtype == np.float32
    for i in range(n):
        np.testing.assert_array_equal(
            batch[i], state.build_state(robot[i], ranges[i], obstacles[i], goal[i], valid[i])
        )


def test_out_buffer_is_filled_in_place() -> None:
    out = np.full((2, 24), 7.0, dtype=np.float32)
    res = state.build_states(np.zeros((2, 2)), np.ones((2, 8)), np.zeros((2, 0, 2)), np.ones((2, 2)), out=out)
    assert res is out
    assert (out[:, state.OBSTACLES] == -100.0).all()
    single = np.zeros(24, dtype=np.float32)
    state.build_state(np.zeros(2), np.ones(8), np.zeros((1, 2)), np.ones(2), out=single)
    assert single[10:12].tolist() == [0.0, 0.0] and single[12] == -100.0
