"""The sim's pre-built telemetry packers (sim/fastpack.py) make pymavlink's frames byte for byte."""

from __future__ import annotations

import numpy as np
import pytest
from qnav.link import protocol
from qnav.link.packers import MessagePacker
from qnav.link.protocol import mavlink


def random_args(g: np.random.Generator, name: str) -> tuple:
    """Constructor arguments for one message: random, with zeros often (trailing-zero truncation)."""
    def f() -> float:
        return 0.0 if g.random() < 0.3 else float(np.float32(g.normal(0.0, 100.0)))

    def u(bits: int) -> int:
        return 0 if g.random() < 0.3 else int(g.integers(0, 2**bits, dtype=np.uint64))

    if name == "DISTANCE_SENSOR":
        quat = tuple(f() for _ in range(4)) if g.random() < 0.5 else (0, 0, 0, 0)
        return (u(32), u(16), u(16), u(16), u(8), u(8), u(8), u(8), f(), f(), quat, u(8))[: int(g.integers(8, 13))]
    if name == "OBSTACLE_DISTANCE_3D":
        return (u(32), u(8), u(8), u(16), f(), f(), f(), f(), f())
    if name == "DEBUG_VECT":
        return (bytes(g.choice([b"GOAL", b"", b"0123456789"])), u(64), f(), f(), f())
    return (u(32), f(), f(), f(), f(), f(), f())


PACKERS = [
    protocol.DISTANCE_SENSOR_PACKER,
    protocol.OBSTACLE_DISTANCE_3D_PACKER,
    protocol.DEBUG_VECT_PACKER,
    protocol.LOCAL_POSITION_NED_PACKER,
]


@pytest.mark.parametrize("packer", PACKERS, ids=lambda p: p.cls.msgname)
def test_frames_equal_pymavlink(packer: MessagePacker) -> None:
    g = np.random.default_rng(packer.msg_id)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    decoder = mavlink.MAVLink(None)
    for i in range(600):
        mav.seq = int(g.integers(0, 256))
        mav.srcSystem, mav.srcComponent = int(g.integers(0, 256)), int(g.integers(0, 256))
        args = random_args(g, packer.cls.msgname)
        ref = packer.cls(*args).pack(mav)
        got = packer.encode(*args).pack(mav)
        assert got == ref, (i, args)
        assert decoder.decode(bytearray(got)).get_type() == packer.cls.msgname


def test_world_set_frames_and_sequence_through_the_link() -> None:
    """encode_world_set's stand-ins interleave with pymavlink messages in one sequence, as before."""
    from qnav.core.frames import MapFrame

    frame = MapFrame.for_map(600.0)
    sample = protocol.WorldSample(1234, np.linspace(0.0, 150.0, 8), np.array([[10.0, 20.0], [300.0, 0.0]]),
                                  np.array([500.0, 40.0]), 15.0)
    fast_mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    ref_mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    msgs = protocol.encode_world_set(fast_mav, sample, frame, 150.0, 848.5)
    assert [m.get_type() for m in msgs] == ["DISTANCE_SENSOR"] * 8 + ["OBSTACLE_DISTANCE_3D"] * 2 + ["DEBUG_VECT"]
    assert msgs[3].current_distance == msgs[3].message().current_distance
    for m in msgs:
        ref = m.message().pack(ref_mav)
        assert m.pack(fast_mav) == ref
        fast_mav.seq = ref_mav.seq = (fast_mav.seq + 1) % 256


def test_signed_links_fall_back_to_pymavlink() -> None:
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    ref = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    for m in (mav, ref):
        m.signing.secret_key = bytes(range(32))
        m.signing.link_id = 3
        m.signing.timestamp = 1000
        m.signing.sign_outgoing = True
    args = (5, 1.0, 2.0, 3.0, 0.0, 0.0, 0.0)
    assert protocol.LOCAL_POSITION_NED_PACKER.encode(*args).pack(mav) == (
        mavlink.MAVLink_local_position_ned_message(*args).pack(ref)
    )
    assert mav.signing.timestamp == ref.signing.timestamp == 1001


def reference_world_set(mav: mavlink.MAVLink, sample: protocol.WorldSample, frame, d_max: float, diag: float) -> list:
    """The world set as numpy and pymavlink built it before the fast path (MapFrame.to_ned, px_to_cm)."""
    t = int(sample.time_boot_ms)
    max_cm = int(protocol.px_to_cm(d_max, frame))
    out = [
        mav.distance_sensor_encode(t, 0, max_cm, int(cm), protocol.DISTANCE_SENSOR_TYPE, i,
                                   protocol.SENSOR_ORIENTATIONS[i], protocol.DISTANCE_COVARIANCE_UNKNOWN)
        for i, cm in enumerate(np.minimum(protocol.px_to_cm(sample.ranges_px, frame), max_cm))
    ]
    for j, (north, east) in enumerate(frame.to_ned(sample.balls_px)):
        out.append(mav.obstacle_distance_3d_encode(t, protocol.OBSTACLE_SENSOR_TYPE, mavlink.MAV_FRAME_LOCAL_NED, j,
                                                   float(north), float(east), float(frame.down_m), 0.0,
                                                   float(diag * frame.scale)))
    g = frame.to_ned(sample.goal_px)
    out.append(mav.debug_vect_encode(protocol.GOAL_DEBUG_VECT_NAME.encode(), t * 1000, float(g[0]), float(g[1]),
                                     float(sample.goal_radius_px * frame.scale)))
    return out


def test_world_set_equals_the_numpy_reference() -> None:
    """Random samples (half-cm ties in the ranges, offset frames): the same frames as the old encoder."""
    from qnav.core.frames import MapFrame

    g = np.random.default_rng(4)
    for i in range(400):
        frame = MapFrame.for_map(600.0, offset_ne=tuple(g.uniform(-50.0, 50.0, size=2)) if i % 2 else (0.0, 0.0))
        ranges = g.uniform(0.0, 160.0, size=8).astype(np.float32).astype(np.float64)
        ranges[: i % 4] = np.round(ranges[: i % 4] * 2.0) / 2.0 + 0.05  # 0.5 cm ties at scale 0.1
        k = int(g.integers(0, 7))
        sample = protocol.WorldSample(int(g.integers(0, 2**31)), ranges, g.uniform(0.0, 600.0, size=(k, 2)),
                                      g.uniform(0.0, 600.0, size=2), 15.0)
        mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        ref = [m.pack(mav) for m in reference_world_set(mav, sample, frame, 150.0, 848.5)]
        got = [m.pack(mav) for m in protocol.encode_world_set(mav, sample, frame, 150.0, 848.5)]
        assert got == ref, i
