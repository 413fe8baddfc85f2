"""The sim's wire contract: setpoint rules, event texts, world-set units and axes, endpoints, clock."""

from __future__ import annotations

import numpy as np
import pytest
from qnav.core import model
from qnav.core.errors import QnavError
from qnav.core.frames import MapFrame
from qnav.link import protocol
from qnav.link.endpoint import LinkError, parse_endpoint
from qnav.link.protocol import EventKind, mavlink
from qnav.sim.clock import RealTimePacer, SimClock


@pytest.mark.parametrize("mask", [0x0DF8, 0x09F8, 0x0DFC, 0x05F8])
def test_position_only_masks_are_accepted(mask):
    assert protocol.setpoint_problem(mavlink.MAV_FRAME_LOCAL_NED, mask, 1.0, 2.0) is None


@pytest.mark.parametrize(
    ("frame", "mask", "word"),
    [
        (mavlink.MAV_FRAME_GLOBAL, 0x0DF8, "frame"),
        (mavlink.MAV_FRAME_LOCAL_ENU, 0x0DF8, "frame"),
        (mavlink.MAV_FRAME_LOCAL_NED, 0x0DC7, "x/y"),  # velocity only
        (mavlink.MAV_FRAME_LOCAL_NED, 0x0DC0, "velocity"),  # position + velocity
        (mavlink.MAV_FRAME_LOCAL_NED, 0x0C38, "velocity/acceleration"),  # position + acceleration
        (mavlink.MAV_FRAME_LOCAL_NED, 0x0DF8 | 0x0002, "x/y"),
        (mavlink.MAV_FRAME_LOCAL_NED, 0x0DF8 | 0x0200, "force"),
    ],
)
def test_other_frames_and_masks_are_rejected_with_a_reason(frame, mask, word):
    problem = protocol.setpoint_problem(frame, mask, 1.0, 2.0)
    assert problem is not None and word in problem


@pytest.mark.parametrize("frame", sorted(protocol.SETPOINT_FRAMES))
def test_the_ardupilot_rover_setpoint_frames_are_accepted(frame):
    assert protocol.setpoint_problem(frame, 0x0DF8, 1.0, 2.0) is None


def test_lat_lon_round_trips_through_the_local_frame():
    origin = protocol.DEFAULT_ORIGIN_LAT_LON_ALT
    for north, east in [(0.0, 0.0), (12.5, -40.0), (-300.0, 250.0)]:
        lat, lon = protocol.ned_to_lat_lon(origin, north, east)
        assert protocol.lat_lon_to_ned(origin, lat, lon) == pytest.approx((north, east), abs=1e-6)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_setpoints_are_rejected(bad):
    assert "finite" in protocol.setpoint_problem(mavlink.MAV_FRAME_LOCAL_NED, 0x0DF8, bad, 0.0)
    assert "finite" in protocol.setpoint_problem(mavlink.MAV_FRAME_LOCAL_NED, 0x0DF8, 0.0, bad)


def test_event_texts_round_trip_and_fit_statustext():
    for kind in EventKind:
        for detail in ("", "ball 2", "x" * 80):
            text = protocol.event_text(kind, detail)
            assert len(text) <= protocol.STATUSTEXT_MAX
            parsed = protocol.parse_event(text.encode())
            assert parsed is not None and parsed[0] is kind
            if detail and len(detail) < 30:
                assert parsed[1] == detail
    assert protocol.parse_event("PreArm: something else") is None


def test_sensor_orientations_are_the_mavlink_yaw_rotations_of_the_sensor_bearings():
    # MAV_SENSOR_ROTATION_YAW_{45 i} has enum value i; the bearings are 45 i degrees clockwise from North.
    assert tuple(range(8)) == protocol.SENSOR_ORIENTATIONS
    north_east = MapFrame.for_map(600).delta_to_ned(model.SENSOR_DIRECTIONS)
    bearings = np.degrees(np.arctan2(north_east[:, 1], north_east[:, 0])) % 360
    np.testing.assert_allclose(bearings, 45.0 * np.arange(8), atol=1e-9)


def test_world_set_encodes_cm_metres_and_axes_and_decodes_back():
    frame = MapFrame.for_map(600)
    mav = mavlink.MAVLink(None, 1, 1)
    sample = protocol.WorldSample(
        time_boot_ms=1234,
        ranges_px=np.array([150.0, 12.34, 0.0, 99.99, 150.0, 1.0, 2.0, 3.0]),
        balls_px=np.array([[100.0, 500.0], [550.5, 30.25]]),
        goal_px=np.array([300.0, 100.0]),
        goal_radius_px=30.0,
    )
    msgs = protocol.encode_world_set(mav, sample, frame, 150.0, 848.5)
    kinds = [m.get_type() for m in msgs]
    assert kinds == ["DISTANCE_SENSOR"] * 8 + ["OBSTACLE_DISTANCE_3D"] * 2 + ["DEBUG_VECT"]
    parser = mavlink.MAVLink(None)
    decoded = [parser.decode(bytearray(m.pack(mav))) for m in msgs]
    for i, m in enumerate(decoded[:8]):
        assert m.time_boot_ms == 1234 and m.id == i and m.orientation == i
        assert m.max_distance == 1500 and m.min_distance == 0  # 150 px = 15 m
        idx, px = protocol.decode_distance_sensor(m, frame)
        assert idx == i and abs(px - sample.ranges_px[i]) <= 0.05 + 1e-9
    for j, m in enumerate(decoded[8:10]):
        assert m.frame == mavlink.MAV_FRAME_LOCAL_NED and m.obstacle_id == j and m.time_boot_ms == 1234
        # x = north = (600 − y)·0.1, y = east = x·0.1
        assert m.x == pytest.approx((600 - sample.balls_px[j, 1]) * 0.1, abs=1e-5)
        assert m.y == pytest.approx(sample.balls_px[j, 0] * 0.1, abs=1e-5)
        _, xy = protocol.decode_obstacle(m, frame)
        np.testing.assert_allclose(xy, sample.balls_px[j], atol=1e-4)
    goal = decoded[10]
    assert goal.time_usec == 1234 * 1000
    xy, radius = protocol.decode_goal(goal, frame)
    np.testing.assert_allclose(xy, [300.0, 100.0], atol=1e-4)
    assert radius == pytest.approx(30.0)


def test_world_set_can_be_limited_to_some_streams():
    frame = MapFrame.for_map(600)
    mav = mavlink.MAVLink(None, 1, 1)
    sample = protocol.WorldSample(5, np.full(8, 150.0), np.zeros((3, 2)) + 100, np.array([1.0, 2.0]), 30.0)
    only = protocol.encode_world_set(
        mav, sample, frame, 150.0, 848.5, frozenset({mavlink.MAVLINK_MSG_ID_DEBUG_VECT})
    )
    assert [m.get_type() for m in only] == ["DEBUG_VECT"]


@pytest.mark.parametrize(
    ("text", "kind", "host", "port"),
    [
        ("udpin:127.0.0.1:14550", "udpin", "127.0.0.1", 14550),
        ("udpin://127.0.0.1:0", "udpin", "127.0.0.1", 0),
        ("udpout:127.0.0.1:14550", "udpout", "127.0.0.1", 14550),
        ("udp:127.0.0.1:14551", "udpin", "127.0.0.1", 14551),
        ("tcp:127.0.0.1:5760", "tcp", "127.0.0.1", 5760),
        ("tcpin:[::1]:5760", "tcpin", "::1", 5760),
    ],
)
def test_endpoint_strings(text, kind, host, port):
    spec = parse_endpoint(text)
    assert (spec.kind, spec.host, spec.port) == (kind, host, port)


@pytest.mark.parametrize(
    "text",
    ["", "serial:/dev/tty", "udpin:127.0.0.1", "udpin:127.0.0.1:x", "udpout:h:0", "udpin:127.0.0.1:70000"],
)
def test_bad_endpoint_strings_are_one_line_errors(text):
    with pytest.raises(LinkError) as err:
        parse_endpoint(text, serial=False)
    assert "\n" not in str(err.value)


def test_clock_is_integer_and_monotonic_across_period_changes():
    c = SimClock(0.1)
    for _ in range(3):
        c.advance()
    assert (c.step, c.time_boot_ms, c.time_usec) == (3, 300, 300_000)
    c.set_step_period(0.0015)
    c.advance()
    assert c.time_boot_ms == 301 and c.elapsed_us == 301_500
    with pytest.raises(QnavError):
        c.set_step_period(0.0001)


def test_pacer_drops_a_large_backlog_instead_of_bursting():
    p = RealTimePacer(0.1, 2.0, now=0.0)
    assert p.wall_period_s == pytest.approx(0.05)
    assert not p.due(0.04) and p.due(0.05)
    p.advance(10.0)  # ten seconds late
    assert p.next_deadline == pytest.approx(10.05)
    with pytest.raises(QnavError):
        RealTimePacer(0.1, 0.0)


def test_targets_us_accepts_broadcast_and_own_ids_only():
    mav = mavlink.MAVLink(None, 255, 190)
    assert protocol.targets_us(mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0), 1, 1)
    assert protocol.targets_us(mav.command_long_encode(0, 0, 400, 0, 1, 0, 0, 0, 0, 0, 0), 1, 1)
    assert not protocol.targets_us(mav.command_long_encode(2, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0), 1, 1)
    assert not protocol.targets_us(mav.command_long_encode(1, 100, 400, 0, 1, 0, 0, 0, 0, 0, 0), 1, 1)


def test_map_uid2_round_trips_and_ignores_untagged_ids():
    digest = "28a601f6ae0d306093c57e3fa2cf8c409810deb4388eeda35254d6a55e3b8efc"
    uid2 = protocol.encode_map_uid2(digest)
    assert len(uid2) == 18 and uid2[:8] == b"QNAVMAP1" and uid2[8:16].hex() == digest[:16]
    assert uid2[16:] == b"\0\0"
    assert protocol.encode_map_uid2(digest[:16].upper()) == uid2  # a prefix is enough
    assert protocol.decode_map_uid2(uid2) == digest[:16]
    assert protocol.decode_map_uid2(list(uid2)) == digest[:16]  # pymavlink decodes uint8_t[18] as a list
    # A real autopilot: zeros, or the board's unique id; malformed values are not a map either.
    for other in ([0] * 18, bytes(range(18)), b"QNAVMAP1", uid2[:17], [256] * 18, "QNAVMAP1", None):
        assert protocol.decode_map_uid2(other) is None
    for bad in ("", "28a601f6", "zz" * 8):
        with pytest.raises(ValueError, match="hex digits"):
            protocol.encode_map_uid2(bad)


@pytest.mark.parametrize(
    ("autopilot", "custom_mode", "name"),
    [
        (mavlink.MAV_AUTOPILOT_PX4, 50593792, "AUTO.LOITER"),  # what PX4 SIH reports at the end of a drive
        (mavlink.MAV_AUTOPILOT_PX4, 6 << 16, "OFFBOARD"),
        (mavlink.MAV_AUTOPILOT_PX4, (4 << 16) | (4 << 24), "AUTO.MISSION"),
        (mavlink.MAV_AUTOPILOT_PX4, 99 << 16, "main mode 99"),
        (mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 4, "HOLD"),
        (mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 15, "GUIDED"),
        (mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 77, "custom mode 77"),
    ],
)
def test_modes_are_named_as_their_autopilot_names_them(autopilot, custom_mode, name):
    assert protocol.mode_name(autopilot, custom_mode) == name


def test_a_link_with_nobody_to_send_to_neither_sends_nor_logs(tmp_path):
    from qnav.link.link import MavlinkLink
    from qnav.link.tlog import TlogWriter

    tlog = TlogWriter(tmp_path / "x.tlog")
    link = MavlinkLink("udpin:127.0.0.1:0", 1, 158, tlog=tlog)
    try:
        hb = link.encoder.heartbeat_encode(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        assert link.send([hb, hb]) == [] and link.send_one(hb) is None
        assert link.stats.unsent_no_peer == 3 and link.stats.frames_out == 0
        assert link.encoder.seq == 0  # nothing was packed either
    finally:
        link.close()
        tlog.close()
    assert (tmp_path / "x.tlog").stat().st_size == 0
