"""Failsafes and robustness of the runtime loop, against the real `qnav sim` over loopback UDP.

Telemetry stopped mid-run → hold within the configured age; the vehicle switched out of GUIDED → no more
setpoints; the vehicle gone → stop; over budget or failed inference → hold; malformed MAVLink and NaN
sensors never crash the loop or produce a non-finite setpoint.
"""

from __future__ import annotations

import itertools
import math
import random
import socket
import threading

import numpy as np
import pytest
from _runtime_helpers import (
    RUNTIME_COMPONENT,
    finite,
    first_solved,
    model_path,
    port_of,
    runtime_url,
    sent_setpoints,
    start_sim,
    tlog_messages,
)
from _sim_client import SimClient
from qnav.agent import evaluate as ev
from qnav.core.frames import MapFrame
from qnav.link.protocol import RoverMode, mavlink
from qnav.runtime.options import RunOptions
from qnav.runtime.run_cli import drive, load_onnx_policy
from qnav.runtime.telemetry import Telemetry
from qnav.sim.scenario import Scenario

EVAL_EPISODE = Scenario(seed=ev.EVAL_SEED, obstacles=4, kappa=0.0, max_steps=150)
LPN = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED


#: Corner-to-corner episodes (≥ 18 steps): long enough to interfere with mid-run.
CORNERS = [
    ((40.0, 560.0), (560.0, 40.0)),
    ((560.0, 560.0), (40.0, 40.0)),
    ((40.0, 40.0), (560.0, 560.0)),
    ((560.0, 40.0), (40.0, 560.0)),
]


@pytest.fixture(scope="module")
def policy():
    return load_onnx_policy(str(model_path()))


@pytest.fixture(scope="module")
def long_episode(policy) -> Scenario:
    """A corner-to-corner episode (static balls) the model solves."""
    candidates = [
        Scenario(map="default", seed=11, obstacles=4, kappa=0.0, start=a, goal=b, max_steps=300) for a, b in CORNERS
    ]
    return first_solved(policy, candidates)


@pytest.fixture(scope="module")
def episode(policy) -> Scenario:
    """An eval episode the model solves."""
    candidates = [Scenario(seed=ev.EVAL_SEED + k, obstacles=4, kappa=0.0, max_steps=150) for k in range(10)]
    return first_solved(policy, candidates)


def set_interval(client: SimClient, msg_id: int, interval_us: float) -> None:
    client.send(
        client.mav.command_long_encode(
            1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, interval_us, 0, 0, 0, 0, 0
        )
    )


def run(sim, policy, tlog, keep: bool = False, **options) -> dict:
    """Drive ``sim`` with the policy; the sim is stopped afterwards unless ``keep``."""
    options.setdefault("connect_timeout_s", 10.0)
    try:
        return drive(policy, runtime_url(sim), RunOptions(**options), tlog_path=tlog)
    finally:
        if not keep:
            sim.stop()


def test_telemetry_stopped_mid_run_holds_within_the_configured_age(policy, long_episode, tmp_path):
    timeout_s = 0.3
    sim = start_sim(long_episode, lockstep=False, speedup=1.0)
    gcs = SimClient(port_of(sim))
    timers: list[threading.Timer] = []

    def at_step(p) -> None:
        if p.step == 4 and not timers:
            set_interval(gcs, LPN, -1)  # the vehicle stops reporting its position
            timers.append(threading.Timer(1.5, set_interval, (gcs, LPN, 0)))  # ... and resumes
            timers[0].start()

    try:
        summary = run(sim, policy, tmp_path / "run.tlog", progress=at_step, telemetry_timeout_s=timeout_s)
    finally:
        for t in timers:
            t.cancel()
        gcs.close()
    assert summary["outcome"] == "goal"  # it drove on once telemetry came back
    # The stale event of the gap (a loaded machine may add others: only the gap's is asserted).
    events = [e for e in summary["failsafes"]["stale_events"] if e["step"] == 4]
    assert len(events) == 1 and events[0]["age_s"] >= timeout_s
    log = tlog_messages(tmp_path / "run.tlog")
    positions = [(t, m) for t, m in log if m.get_type() == "LOCAL_POSITION_NED"]
    gap_start, gap_end = None, None
    for (t0, m0), (t1, _) in itertools.pairwise(positions):
        if t1 - t0 > 1.0:
            gap_start, gap_end, last = t0, t1, m0
            break
    assert gap_start is not None
    hold = MapFrame.for_map(600).to_ned(np.array(events[0]["hold_px"]))
    assert (last.x, last.y) == pytest.approx(tuple(hold), abs=1e-4)
    late = [m for t, m in sent_setpoints(tmp_path / "run.tlog") if gap_start + timeout_s + 0.05 < t < gap_end]
    assert late, "the hold setpoint is re-sent while telemetry is stale"
    assert all((m.x, m.y) == pytest.approx((last.x, last.y), abs=1e-4) for m in late)
    texts = [m.text for t, m in log if m.get_type() == "STATUSTEXT" and m.get_srcComponent() == RUNTIME_COMPONENT]
    assert any("telemetry stale" in text for text in texts)


def test_vehicle_switched_out_of_guided_gets_no_more_setpoints(policy, long_episode, tmp_path):
    sim = start_sim(long_episode, lockstep=False, speedup=1.0)
    gcs = SimClient(port_of(sim))

    def at_step(p) -> None:
        if p.step == 4:  # the pilot takes over: HOLD from a GCS
            gcs.send(
                gcs.mav.command_long_encode(
                    1,
                    1,
                    mavlink.MAV_CMD_DO_SET_MODE,
                    0,
                    mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                    RoverMode.HOLD,
                    0,
                    0,
                    0,
                    0,
                    0,
                )
            )

    try:
        summary = run(sim, policy, tmp_path / "run.tlog", progress=at_step)
    finally:
        gcs.close()
    assert summary["outcome"] == "takeover"
    assert sim.vehicle.mode == RoverMode.HOLD and sim.vehicle.armed  # left as the pilot set it
    log = tlog_messages(tmp_path / "run.tlog")
    engaged = sent_setpoints(tmp_path / "run.tlog")[0][0]
    told = next(
        t
        for t, m in log
        if t > engaged
        and m.get_srcComponent() == 1
        and (
            (m.get_type() == "HEARTBEAT" and m.custom_mode == RoverMode.HOLD)
            or (m.get_type() == "STATUSTEXT" and m.text.startswith("Mode: HOLD"))
        )
    )
    after = [
        m
        for t, m in log
        if t > told
        and m.get_srcComponent() == RUNTIME_COMPONENT
        and m.get_type() in ("SET_POSITION_TARGET_LOCAL_NED", "COMMAND_LONG")
    ]
    assert after == []
    assert summary["steps"] >= 4


def test_vehicle_gone_stops_the_run(policy, long_episode, tmp_path):
    sim = start_sim(long_episode, lockstep=False, speedup=1.0)

    def at_step(p) -> None:
        if p.step == 3:
            sim.request_stop()

    summary = run(
        sim, policy, tmp_path / "run.tlog", progress=at_step, heartbeat_timeout_s=1.0, telemetry_timeout_s=0.3
    )
    assert summary["outcome"] == "link_lost"
    assert summary["failsafes"]["stale_holds"] == 1


def test_over_budget_steps_send_hold_setpoints(policy, tmp_path):
    sim = start_sim(EVAL_EPISODE)
    start = sim.env.pos
    summary = run(sim, policy, tmp_path / "run.tlog", budget_ms=1e-6, max_steps=4)
    assert summary["outcome"] == "max_steps" and summary["steps"] == 4
    assert summary["misses"]["hold_over_budget"] == 4 and summary["misses"]["setpoint_after_budget"] == 4
    assert [row[4] for row in summary["path"]] == [-1] * 4
    np.testing.assert_allclose(sim.env.pos, start, atol=1e-3)  # held
    assert sim.vehicle.mode == RoverMode.HOLD  # commanded at the end


def test_failed_inference_sends_hold_setpoints(policy, tmp_path):
    onnx = pytest.importorskip("onnx")
    from onnx import numpy_helper

    m = onnx.load(str(model_path()))
    for init in m.graph.initializer:
        if init.name.endswith("bias"):
            bias = numpy_helper.to_array(init).copy()
            bias[0] = np.nan
            init.CopyFrom(numpy_helper.from_array(bias, init.name))
            break
    bad = tmp_path / "nan.onnx"
    onnx.save(m, str(bad))
    sim = start_sim(EVAL_EPISODE)
    start = sim.env.pos
    summary = run(sim, load_onnx_policy(str(bad)), tmp_path / "run.tlog", max_steps=3)
    assert summary["outcome"] == "max_steps"
    assert summary["misses"]["hold_inference_failed"] == 3
    np.testing.assert_allclose(sim.env.pos, start, atol=1e-3)
    assert all(finite(m.x, m.y) for _, m in sent_setpoints(tmp_path / "run.tlog"))


def _hostile_datagrams(rng: random.Random, mav) -> list[bytes]:
    """Garbage, broken frames and well-formed frames carrying NaN/inf/nonsense values."""

    def pack(msg) -> bytes:
        frame = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        return frame

    nan, inf = math.nan, math.inf
    good = pack(mav.local_position_ned_encode(0, nan, 1.0, 0.0, 0.0, 0.0, 0.0))
    out = [
        bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300))),
        b"\xfd" * 50,
        bytes([0xFD, 200, 0xFE]) + b"\x00" * 30,  # bad incompat flags
        bytes([0xFD, 255, 0]) + b"\x01" * 20,  # length beyond the datagram
        good[:-3],  # truncated
        good[:-2] + bytes([good[-2] ^ 0xFF, good[-1]]),  # bad CRC
        bytes([0xFE, 9, 0, 1, 1, 0]) + b"\x00" * 9 + b"\x00\x00",  # MAVLink 1 with a wrong CRC
        good,  # NaN position
        pack(mav.local_position_ned_encode(0, 1.0, inf, 0.0, 0.0, 0.0, 0.0)),
        pack(mav.obstacle_distance_3d_encode(0, 0, mavlink.MAV_FRAME_LOCAL_NED, 77, nan, 3.0, 0.0, 0.0, 80.0)),
        pack(mav.obstacle_distance_3d_encode(0, 0, mavlink.MAV_FRAME_LOCAL_NED, 78, -inf, inf, 0.0, 0.0, 80.0)),
        pack(mav.obstacle_distance_3d_encode(0, 0, mavlink.MAV_FRAME_BODY_FRD, 79, 1.0, 1.0, 0.0, 0.0, 80.0)),
        pack(mav.debug_vect_encode(b"GOAL", 0, nan, 10.0, 3.0)),
        pack(mav.distance_sensor_encode(0, 0, 1500, 65535, 0, 9, 99, 255)),  # unknown orientation
        pack(
            mav.set_position_target_local_ned_encode(
                0, 1, RUNTIME_COMPONENT, mavlink.MAV_FRAME_LOCAL_NED, 0x0DF8, nan, 1.0, 0.0, 0, 0, 0, 0, 0, 0, 0, 0
            )
        ),
        pack(mav.statustext_encode(6, b"\xff\xfe not utf-8 \x00")),
    ]
    rng.shuffle(out)
    return [b"".join(out[:3]), *out[3:]]


def test_malformed_mavlink_and_nan_sensors_never_crash_the_loop_or_make_a_nan_setpoint(policy, episode, tmp_path):
    sim = start_sim(episode)
    forger = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)  # posing as the vehicle (no signing)
    rng = random.Random(7)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def at_step(p) -> None:
        target = sim.link.transport.peers[0]  # the runtime's socket, as the sim sees it
        for datagram in _hostile_datagrams(rng, forger):
            sock.sendto(datagram, target)

    try:
        summary = run(sim, policy, tmp_path / "run.tlog", progress=at_step)
    finally:
        sock.close()
    assert summary["outcome"] == "goal"
    link, fixed = summary["link"], summary["sanitised"]
    assert link["junk_bytes"] > 0 and link["bad_frames"] > 0
    for what in (
        "position_non_finite",
        "obstacle_non_finite",
        "obstacle_frame",
        "goal_non_finite",
        "range_unknown_orientation",
        "goal_message_invalid",
    ):
        assert fixed.get(what, 0) > 0, what
    setpoints = sent_setpoints(tmp_path / "run.tlog")
    assert setpoints and all(finite(m.x, m.y, m.z) for _, m in setpoints)
    assert not any("finite" in reason for reason in sim.vehicle.setpoints_rejected)


def test_telemetry_values_are_sanitised_and_counted():
    frame = MapFrame.for_map(600)
    tel = Telemetry(frame, 150.0, (600.0, 600.0), 500)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    north, east = frame.to_ned(np.array([100.0, 100.0]))
    assert tel.on_position(mav.local_position_ned_encode(1000, north, east, 0, 0, 0, 0), 0)
    assert not tel.on_position(mav.local_position_ned_encode(900, north, east, 0, 0, 0, 0), 0)  # older
    assert not tel.on_position(mav.local_position_ned_encode(2000, math.nan, east, 0, 0, 0, 0), 0)
    assert tel.on_position(mav.local_position_ned_encode(2000, -50.0, 500.0, 0, 0, 0, 0), 0)
    assert (tel.x, tel.y) == (600.0, 600.0)  # clamped into the arena
    tel.on_distance(mav.distance_sensor_encode(2000, 0, 1500, 1501, 0, 0, 0, 255))  # beyond max: no return
    tel.on_distance(mav.distance_sensor_encode(2000, 0, 5000, 4000, 0, 1, 1, 255))  # beyond d_max: capped
    tel.on_distance(mav.distance_sensor_encode(2000, 0, 1500, 330, 0, 2, 2, 255))
    assert tel.ranges[:3] == [150.0, 150.0, pytest.approx(33.0)]
    tel.on_obstacle(mav.obstacle_distance_3d_encode(2000, 0, mavlink.MAV_FRAME_LOCAL_NED, 3, 1e6, -1e6, 0, 0, 1))
    assert tel.obstacles() == [(-600.0, -600.0)]  # clamped far outside, still an obstacle
    assert tel.sanitised == {
        "position_out_of_order": 1,
        "position_non_finite": 1,
        "position_outside_arena": 1,
        "obstacle_out_of_range": 1,
    }


def test_hostile_obstacle_tracks_stay_bounded_and_age_by_receipt():
    """65 536 OBSTACLE_DISTANCE_3D with distinct ids, all stamped 0xFFFFFFFF: at most MAX_TRACKS are kept, the
    sender's stamp buys nothing (they age from when they were heard), and the step's input stays small."""
    from qnav.runtime.telemetry import MAX_TRACKS

    frame = MapFrame.for_map(600)
    tel = Telemetry(frame, 150.0, (600.0, 600.0), 500)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    north, east = frame.to_ned(np.array([100.0, 100.0]))
    tel.on_position(mav.local_position_ned_encode(1000, north, east, 0, 0, 0, 0), 0)
    for k in range(65_536):
        tel.on_obstacle(mav.obstacle_distance_3d_encode(0xFFFFFFFF, 0, mavlink.MAV_FRAME_LOCAL_NED, k, 10.0,
                                                        10.0, 0, 0, 100))
    assert len(tel.tracks) == MAX_TRACKS and len(tel.obstacles()) == MAX_TRACKS
    assert tel.sanitised["obstacle_track_evicted"] == 65_536 - MAX_TRACKS
    tel.on_position(mav.local_position_ned_encode(1600, north, east, 0, 0, 0, 0), 0)  # 600 ms later, none heard
    assert tel.obstacles() == []


def test_a_vehicle_goal_outside_the_map_is_refused_and_counted():
    frame = MapFrame.for_map(600)
    tel = Telemetry(frame, 150.0, (600.0, 600.0), 500)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    assert not tel.on_goal_vect(mav.debug_vect_encode(b"GOAL", 0, 1e30, 10.0, 3.0))
    assert tel.vehicle_goal is None and tel.sanitised == {"goal_out_of_range": 1}
    north, east = frame.to_ned(np.array([300.0, 200.0]))
    assert tel.on_goal_vect(mav.debug_vect_encode(b"GOAL", 0, float(north), float(east), 3.0))
    assert tel.vehicle_goal == pytest.approx((300.0, 200.0))


def test_a_repeated_vehicle_goal_is_no_news_and_a_repeated_bad_one_is_counted_again():
    """Every world set carries the goal: the same values again change nothing (and are not decoded again);
    a refused value is refused and counted every time it comes; a new value moves the goal."""
    frame = MapFrame.for_map(600)
    tel = Telemetry(frame, 150.0, (600.0, 600.0), 500)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    north, east = frame.to_ned(np.array([300.0, 200.0]))
    goal = mav.debug_vect_encode(b"GOAL", 0, float(north), float(east), 3.0)
    assert tel.on_goal_vect(goal)
    radius = tel.goal_radius
    assert radius == pytest.approx(30.0)
    for t in range(1, 4):
        assert not tel.on_goal_vect(mav.debug_vect_encode(b"GOAL", t * 1000, float(north), float(east), 3.0))
    assert tel.vehicle_goal == pytest.approx((300.0, 200.0)) and tel.goal_radius == radius
    for _ in range(3):
        assert not tel.on_goal_vect(mav.debug_vect_encode(b"GOAL", 0, 1e30, 10.0, 3.0))
        assert not tel.on_goal_vect(mav.debug_vect_encode(b"GOAL", 0, math.nan, 10.0, 3.0))
    assert tel.sanitised == {"goal_out_of_range": 3, "goal_non_finite": 3}
    assert tel.vehicle_goal == pytest.approx((300.0, 200.0))
    assert not tel.on_goal_vect(mav.debug_vect_encode(b"OTHER", 0, float(north), float(east), 3.0))
    assert not tel.on_goal_vect(goal)  # the accepted goal again, after others: still no news
    north2, east2 = frame.to_ned(np.array([310.0, 200.0]))
    assert tel.on_goal_vect(mav.debug_vect_encode(b"GOAL", 0, float(north2), float(east2), 4.0))
    assert tel.vehicle_goal == pytest.approx((310.0, 200.0)) and tel.goal_radius == pytest.approx(40.0)


# ------------------------------------------------------------------------------- abnormal ends
@pytest.mark.parametrize("abnormal_end", ["hold", "leave"])
def test_a_lost_world_ends_the_run_and_holds_the_vehicle(policy, abnormal_end):
    """The world's range sensors stop while the vehicle keeps reporting positions (a dead perception): the run
    ends world_lost and the vehicle is commanded to HOLD; with abnormal_end "leave" it is left as it is. (Down
    the open corridor between the map's polygons, so the steps on the last ranges hit nothing.)"""
    corridor = Scenario(map="default", obstacles=0, kappa=0.0, start=(40.0, 290.0), goal=(560.0, 290.0))
    sim = start_sim(corridor, lockstep=False, speedup=1.0, failsafe_timeout_s=0.0)
    gcs = SimClient(port_of(sim))

    def at_step(p) -> None:
        if p.step == 3:
            set_interval(gcs, mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR, -1)

    try:
        summary = run(sim, policy, None, progress=at_step, world_timeout_s=0.5,
                      abnormal_end=abnormal_end, keep=True)
        snap = sim.snapshot()
    finally:
        gcs.close()
        sim.stop()
    assert summary["outcome"] == "world_lost" and summary["steps"] >= 3
    if abnormal_end == "hold":
        assert summary["end_hold"] == "MAV_RESULT_ACCEPTED" and snap["mode"] == RoverMode.HOLD and snap["armed"]
    else:
        assert summary["end_hold"] is None and snap["mode"] == RoverMode.GUIDED


@pytest.mark.parametrize("abnormal_end", ["hold", "leave"])
def test_an_error_in_the_loop_holds_the_vehicle_then_stops(policy, long_episode, abnormal_end):
    """A runtime error mid-drive (here raised by the progress callback) commands HOLD before the error
    propagates, unless abnormal_end is "leave"."""
    sim = start_sim(long_episode, lockstep=False, speedup=1.0, failsafe_timeout_s=0.0)

    def at_step(p) -> None:
        if p.step == 3:
            raise RuntimeError("injected failure")

    try:
        with pytest.raises(RuntimeError, match="injected failure"):
            drive(policy, runtime_url(sim), RunOptions(progress=at_step, abnormal_end=abnormal_end,
                                                       connect_timeout_s=10.0))
        snap = sim.snapshot()
    finally:
        sim.stop()
    if abnormal_end == "hold":
        assert snap["mode"] == RoverMode.HOLD and snap["armed"]
    else:
        assert snap["mode"] == RoverMode.GUIDED


@pytest.mark.parametrize(
    ("outcome", "hold", "leave"),
    [
        ("goal", True, True), ("max_steps", True, True), ("interrupted", True, True),
        ("collision", True, False), ("timeout", True, False), ("world_lost", True, False),
        ("link_lost", True, False), ("error", True, False),
        ("takeover", False, False), ("disarmed", False, False),
    ],
)
def test_which_ends_command_hold(outcome, hold, leave):
    """Normal ends always hold; abnormal ones hold unless told to leave; a takeover or a disarm never (the
    vehicle is someone else's then)."""
    from qnav.runtime.ends import RunEnd

    for abnormal_end, expected in (("hold", hold), ("leave", leave)):
        end = RunEnd(RunOptions(abnormal_end=abnormal_end).validate())
        end.record(outcome)
        assert end.should_hold() is expected, (outcome, abnormal_end)


# ----------------------------------------------------------------------------------- world ownership
def test_the_world_is_taken_only_from_the_component_that_owns_it(policy):
    """Once a perception component (158) is heard, range sensors, obstacles and the goal from any other
    component — an autopilot re-sending what it heard, or its own downward range finder — are ignored, and
    uncounted in the sanitised figures (they are not bad input, just not ours)."""
    from pymavlink.dialects.v20 import ardupilotmega as dialect
    from qnav.link import protocol
    from qnav.link.link import MavlinkLink
    from qnav.runtime.companion import Companion

    link = MavlinkLink("udpin:127.0.0.1:0", 1, 191)
    try:
        c = Companion(policy, link, RunOptions())
        hb = dialect.MAVLink(None, 1, 1).heartbeat_encode(
            mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 0
        )
        autopilot, perception = dialect.MAVLink(None, 1, 1), dialect.MAVLink(None, 1, protocol.PERCEPTION_COMPONENT_ID)

        def msg(mav, m):  # a message as received: packed and decoded with its source ids
            return dialect.MAVLink(None).parse_char(m.pack(mav))

        c.handle(msg(autopilot, hb), 0)
        assert c.vehicle.known and c.world_component == 1

        def ranges(mav, cm):
            return [msg(mav, mav.distance_sensor_encode(5, 0, 1500, cm, 0, i, i, 0)) for i in range(8)]

        for m in ranges(perception, 1000):
            c.handle(m, 0)
        assert c.world_component == protocol.PERCEPTION_COMPONENT_ID
        assert c.telemetry.ranges == pytest.approx([100.0] * 8)
        for m in ranges(autopilot, 200):  # the autopilot's echo of other values
            c.handle(m, 0)
        down = autopilot.distance_sensor_encode(5, 0, 1500, 30, 0, 9, mavlink.MAV_SENSOR_ROTATION_PITCH_270, 0)
        c.handle(msg(autopilot, down), 0)
        c.handle(msg(autopilot, autopilot.obstacle_distance_3d_encode(5, 0, mavlink.MAV_FRAME_LOCAL_NED, 3,
                                                                      10.0, 10.0, 0.0, 0.0, 100.0)), 0)
        assert c.telemetry.ranges == pytest.approx([100.0] * 8) and c.telemetry.tracks == {}
        assert c.ignored_world_messages == 10 and "range_unknown_orientation" not in c.telemetry.sanitised
    finally:
        link.close()


def test_the_goal_record_of_a_run_is_bounded(policy):
    """A GCS may move the goal without end: the summary keeps the first goal and the newest ones."""
    from qnav.link.link import MavlinkLink
    from qnav.runtime.companion import MAX_GOAL_RECORDS, Companion

    link = MavlinkLink("udpin:127.0.0.1:0", 1, 191)
    try:
        c = Companion(policy, link, RunOptions())
        for k in range(3 * MAX_GOAL_RECORDS):
            c.set_goal((100.0 + k % 300, 200.0), "gcs")
        assert len(c.goals) == MAX_GOAL_RECORDS and c.goals[0][1] == 100.0
        assert c.goals_dropped == 2 * MAX_GOAL_RECORDS and c.goals[-1][1] == 100.0 + (3 * MAX_GOAL_RECORDS - 1) % 300
    finally:
        link.close()
