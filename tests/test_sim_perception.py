"""Perception mode: the world runs beside another vehicle as MAVLink component 158 and routes its traffic.

The "other vehicle" is the SITL itself with ``publish_world=False`` (a bare autopilot on an empty map);
the perception component follows its LOCAL_POSITION_NED on the default map with moving balls. The client
talks only to the perception component's endpoint, as the runtime would.
"""

from __future__ import annotations

import itertools
import time

import numpy as np
import pytest
from _sim_client import SimClient
from conftest import ref_ray_reading
from qnav.core import model
from qnav.core.frames import MapFrame
from qnav.core.maps import load_map
from qnav.link import protocol
from qnav.link.protocol import mavlink
from qnav.sim.perception import PerceptionConfig, PerceptionSim
from qnav.sim.scenario import GoalChange, Scenario
from qnav.sim.sitl import SimConfig, VehicleSim

FRAME = MapFrame.for_map(600)
BALLS = ((500.0, 500.0), (450.0, 300.0), (300.0, 560.0), (550.0, 60.0))


@pytest.fixture
def rig(tmp_path):
    bare = Scenario(map="empty", obstacles=0, kappa=0.0, start=(60.0, 140.0), goal=(550.0, 550.0))
    vehicle = VehicleSim(
        SimConfig(
            scenario=bare,
            mavlink="udpin:127.0.0.1:0",
            lockstep=True,
            lockstep_timeout_s=0.0,
            failsafe_timeout_s=0.0,
            publish_world=False,
        )
    ).start()
    world = Scenario(map="default", obstacles=4, kappa=5.0, seed=8, balls=BALLS, goal=(300.0, 300.0))
    perception = PerceptionSim(
        PerceptionConfig(
            scenario=world,
            vehicle=f"udpout:{vehicle.endpoint.split(':', 1)[1]}",
            mavlink="udpin:127.0.0.1:0",
            log_dir=tmp_path / "plog",
        )
    ).start()
    client = SimClient(int(perception.endpoint.rsplit(":", 1)[1]))
    yield vehicle, perception, client
    client.close()
    perception.stop()
    vehicle.stop()


def test_perception_publishes_the_world_around_the_external_vehicle(rig, tmp_path):
    vehicle, perception, c = rig
    c.heartbeat()
    first = c.collect_step(after_ms=-1, timeout=10.0)  # the vehicle's LOCAL_POSITION_NED, forwarded
    assert first.lpn.get_srcComponent() == protocol.VEHICLE_COMPONENT_ID
    # The perception component asked the vehicle for LOCAL_POSITION_NED every step period.
    deadline = time.monotonic() + 5.0
    while (
        vehicle.streams[mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED] != 100_000 and time.monotonic() < deadline
    ):
        time.sleep(0.01)
    assert vehicle.streams[mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED] == 100_000
    # Commands reach the vehicle through the router, acknowledgements come back.
    assert c.arm().result == mavlink.MAV_RESULT_ACCEPTED
    assert c.guided().result == mavlink.MAV_RESULT_ACCEPTED
    assert vehicle.snapshot()["armed"] and perception.snapshot()["forwarded"]["to_vehicle"] >= 3

    polys = [p.tolist() for p in load_map("default").polygons]
    steps, world_steps = [], []
    for k in range(12):  # east along y = 140 into polygon A (x ≥ ~97) of the perception's map, 10 px a report
        steps.append(c.step_to(first.ne[0], first.ne[1] + 1.0 * (k + 1)))
        world_steps.append(perception.snapshot()["world_steps"])
    # The balls step once per B = 30 px of the vehicle's travel: at the 3rd, 6th, 9th and 12th report.
    assert world_steps == [0, 0, 1, 1, 1, 2, 2, 2, 3, 3, 3, 4]
    assert perception.snapshot()["travelled_px"] == pytest.approx(120.0, abs=0.01)
    for s in steps:
        assert len(s.ranges_cm) == 8 and len(s.obstacles) == 4 and s.goal is not None
        q = FRAME.to_px(s.ne)
        balls = [tuple(FRAME.to_px(np.array(s.obstacles[j]))) for j in range(4)]
        for i in range(8):
            ref = ref_ray_reading(
                tuple(q), tuple(model.SENSOR_DIRECTIONS[i]), polys, 600, 600, balls, model.BALL_RADIUS
            )
            assert abs(s.ranges_cm[i] / 10.0 - ref) <= 0.06
    for (a, b), (wa, wb) in zip(itertools.pairwise(steps), itertools.pairwise(world_steps), strict=True):
        for j in range(4):
            d = FRAME.to_px(np.array(b.obstacles[j])) - FRAME.to_px(np.array(a.obstacles[j]))
            assert np.linalg.norm(d) == pytest.approx(5.0 if wb > wa else 0.0, abs=2e-3)  # κ per world step
    # World sets come from component 158, stamped with the vehicle's time, before the position they used.
    world_msgs = [
        m for m in c.history if m.get_type() in ("DISTANCE_SENSOR", "OBSTACLE_DISTANCE_3D", "DEBUG_VECT")
    ]
    assert {(m.get_srcSystem(), m.get_srcComponent()) for m in world_msgs} == {
        (1, protocol.PERCEPTION_COMPONENT_ID)
    }
    for s in steps:
        lpn_at = c.history.index(s.lpn)
        ours = [
            i
            for i, m in enumerate(c.history)
            if getattr(m, "time_boot_ms", None) == s.time_ms and m.get_type() == "DISTANCE_SENSOR"
        ]
        assert len(ours) == 8 and max(ours) < lpn_at
    # The virtual collision is reported by the perception component; the real vehicle is not stopped.
    texts = [(m.get_srcComponent(), m.text) for m in c.history if m.get_type() == "STATUSTEXT"]
    assert (protocol.PERCEPTION_COMPONENT_ID, "Collision: polygon A") in texts
    assert vehicle.snapshot()["armed"] and FRAME.to_px(steps[-1].ne)[0] == pytest.approx(180.0, abs=1e-3)
    xy, radius = protocol.decode_goal(steps[-1].goal, FRAME)
    assert xy == pytest.approx([300.0, 300.0], abs=1e-4) and radius == pytest.approx(model.GOAL_RADIUS)


def test_perception_component_answers_for_itself(rig):
    _vehicle, perception, c = rig
    c.heartbeat()
    c.collect_step(after_ms=-1, timeout=10.0)
    c.send(c.mav.param_request_list_encode(1, protocol.PERCEPTION_COMPONENT_ID))
    values = [c.wait(lambda m: m.get_type() == "PARAM_VALUE") for _ in range(len(perception.params.params))]
    assert {v.get_srcComponent() for v in values} == {protocol.PERCEPTION_COMPONENT_ID}
    assert {v.param_id for v in values} >= {"SIM_SEED", "SIM_KAPPA", "SIM_D_MAX"}
    # AUTOPILOT_VERSION names the world's map (the runtime refuses a model trained for another one).
    ack = c.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 148, target=(1, protocol.PERCEPTION_COMPONENT_ID))
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED and ack.get_srcComponent() == protocol.PERCEPTION_COMPONENT_ID
    version = c.wait(lambda m: m.get_type() == "AUTOPILOT_VERSION")
    assert version.get_srcComponent() == protocol.PERCEPTION_COMPONENT_ID
    assert protocol.decode_map_uid2(version.uid2) == load_map("default").hash[:16]
    ack = c.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 9999, target=(1, protocol.PERCEPTION_COMPONENT_ID))
    assert ack.result == mavlink.MAV_RESULT_UNSUPPORTED
    # A parameter question to every component (target 0) about one of its own: it answers, the vehicle is
    # not asked (an autopilot would log an unknown parameter).
    before = perception.snapshot()["forwarded"]["to_vehicle"]
    c.send(c.mav.param_request_read_encode(1, 0, b"SIM_D_MAX", -1))
    value = c.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "SIM_D_MAX")
    assert value.get_srcComponent() == protocol.PERCEPTION_COMPONENT_ID and value.param_value == model.D_MAX
    c.sync()
    assert perception.snapshot()["forwarded"]["to_vehicle"] == before + 1  # only the sync command went on
    hb = c.wait(
        lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == protocol.PERCEPTION_COMPONENT_ID, 3
    )
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_INVALID
    assert perception.snapshot()["vehicle_seen"]


def test_perception_writes_its_own_logs(rig, tmp_path):
    import json

    _vehicle, perception, c = rig
    c.heartbeat()
    first = c.collect_step(after_ms=-1, timeout=10.0)
    c.arm()
    c.guided()
    for _ in range(3):
        c.step_to(*first.ne)
    perception.stop()
    summary = json.loads(next((tmp_path / "plog").glob("*.json")).read_text())
    assert summary["mode"] == "perception" and summary["stats"]["reports"] >= 4
    assert len(summary["episodes"][0]["trajectory"]) == summary["episodes"][0]["steps"] + 1 == 4


def test_perception_follows_a_vehicle_over_tcp():
    """A vehicle serving TCP (like ArduPilot SITL's port 5760); the perception component connects."""
    bare = Scenario(map="empty", obstacles=0, kappa=0.0, start=(300.0, 300.0), goal=(550.0, 550.0))
    vehicle = VehicleSim(
        SimConfig(
            scenario=bare,
            mavlink="tcpin:127.0.0.1:0",
            lockstep=True,
            lockstep_timeout_s=0.0,
            publish_world=False,
        )
    ).start()
    perception = PerceptionSim(
        PerceptionConfig(
            scenario=Scenario(map="default", obstacles=2, kappa=5.0, seed=3, balls=BALLS[:2]),
            vehicle=f"tcp:{vehicle.endpoint.split(':', 1)[1]}",
            mavlink="udpin:127.0.0.1:0",
        )
    ).start()
    c = SimClient(int(perception.endpoint.rsplit(":", 1)[1]))
    try:
        c.heartbeat()
        first = c.collect_step(after_ms=-1, timeout=10.0)
        assert c.arm().result == 0 and c.guided().result == 0
        s = c.step_to(first.ne[0] - 2.0, first.ne[1])
        assert s.time_ms == 100 and len(s.ranges_cm) == 8 and sorted(s.obstacles) == [0, 1]
        assert perception.snapshot()["pos_px"] == pytest.approx([300.0, 320.0], abs=1e-3)
    finally:
        c.close()
        perception.stop()
        vehicle.stop()


# ------------------------------------------------------------------------- the trained world's proportions
def _rig_with(world: Scenario, tmp_path, vehicle_side: str = "udpout"):
    """A bare lockstep vehicle and a perception component; ``vehicle_side`` "udpin" makes the perception
    listen for the vehicle (it learns the vehicle's address from its first frame)."""
    bare = Scenario(map="empty", obstacles=0, kappa=0.0, start=(60.0, 300.0), goal=(550.0, 550.0))
    if vehicle_side == "udpin":
        perception = PerceptionSim(
            PerceptionConfig(scenario=world, vehicle="udpin:127.0.0.1:0", mavlink="udpin:127.0.0.1:0",
                             log_dir=tmp_path / "plog")
        ).start()
        vehicle = VehicleSim(SimConfig(
            scenario=bare, mavlink=f"udpout:127.0.0.1:{perception.vehicle_link.url.rsplit(':', 1)[1]}",
            lockstep=True, lockstep_timeout_s=0.0, failsafe_timeout_s=0.0, publish_world=False,
            log_dir=tmp_path / "vlog",
        )).start()
    else:
        vehicle = VehicleSim(SimConfig(
            scenario=bare, mavlink="udpin:127.0.0.1:0", lockstep=True, lockstep_timeout_s=0.0,
            failsafe_timeout_s=0.0, publish_world=False, log_dir=tmp_path / "vlog",
        )).start()
        perception = PerceptionSim(
            PerceptionConfig(scenario=world, vehicle=f"udpout:{vehicle.endpoint.split(':', 1)[1]}",
                             mavlink="udpin:127.0.0.1:0", log_dir=tmp_path / "plog")
        ).start()
    client = SimClient(int(perception.endpoint.rsplit(":", 1)[1]))
    return vehicle, perception, client


def test_goal_changes_count_from_engagement_and_balls_wait_for_it(tmp_path):
    """Before the vehicle is armed nothing moves and the scenario clock does not run: a goal change at 0.3 s
    comes 0.3 s of vehicle time after engagement, however long the vehicle reported before."""
    world = Scenario(map="default", obstacles=4, kappa=5.0, seed=8, balls=BALLS, goal=(300.0, 300.0),
                     goal_changes=(GoalChange((500.0, 300.0), time_s=0.3),))
    vehicle, perception, c = _rig_with(world, tmp_path)
    try:
        c.heartbeat()
        first = c.collect_step(after_ms=-1, timeout=10.0)
        for _ in range(10):  # one second of reports before arming (setpoints step the lockstep vehicle)
            s = c.step_to(*first.ne)
        assert s.obstacles == first.obstacles  # the balls waited
        assert perception.snapshot()["world_steps"] == 0 and perception.engaged_ms is None
        assert c.arm().result == mavlink.MAV_RESULT_ACCEPTED
        assert c.guided().result == mavlink.MAV_RESULT_ACCEPTED
        texts = []
        for k in range(5):  # 0.1 s a report, each 1 m (10 px) east
            s = c.step_to(first.ne[0], first.ne[1] + 1.0 * (k + 1))
            texts.append([t for t in s.texts if t.startswith("Goal changed")])
        assert perception.engaged_ms == s.time_ms - 500
        assert texts[:2] == [[], []] and texts[2] == ["Goal changed: N 30.00 E 50.00"]
        assert protocol.decode_goal(s.goal, FRAME)[0] == pytest.approx([500.0, 300.0], abs=1e-4)
    finally:
        c.close()
        perception.stop()
        vehicle.stop()


@pytest.mark.parametrize("vehicle_side", ["udpin", "udpout"])
def test_the_stream_request_is_resent_until_acknowledged_and_never_logged_unsent(tmp_path, vehicle_side):
    """On udpin the perception cannot ask before the vehicle has spoken: nothing is sent, nor logged as sent,
    before that; then the request goes out and is acknowledged, and the vehicle streams at the step period."""
    world = Scenario(map="default", obstacles=4, kappa=5.0, seed=8, balls=BALLS, goal=(300.0, 300.0))
    vehicle, perception, c = _rig_with(world, tmp_path, vehicle_side)
    try:
        deadline = time.monotonic() + 10.0
        while perception.snapshot()["stream_ack"] is None and time.monotonic() < deadline:
            time.sleep(0.02)
        snap = perception.snapshot()
        assert snap["stream_ack"] == mavlink.MAV_RESULT_ACCEPTED
        assert vehicle.streams[mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED] == 100_000
        requests = snap["stream_requests"]
    finally:
        c.close()
        perception.stop()
        vehicle.stop()
    from _runtime_helpers import tlog_messages

    logged = [m for _t, m in tlog_messages(next((tmp_path / "plog").glob("*.tlog")))
              if m.get_type() == "COMMAND_LONG" and m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL]
    assert len(logged) == requests >= 1
    # The vehicle heard every logged request and nothing of the world: the world set goes to the runtime only.
    heard = [m for _t, m in tlog_messages(next((tmp_path / "vlog").glob("*.tlog")))
             if m.get_srcComponent() == protocol.PERCEPTION_COMPONENT_ID]
    kinds = {m.get_type() for m in heard}
    assert kinds <= {"HEARTBEAT", "COMMAND_LONG"}
    assert sum(m.get_type() == "COMMAND_LONG" for m in heard) == requests


def test_sampled_balls_keep_clear_of_every_goal_of_the_scenario():
    from qnav.sim.environment import SimEnvironment

    later = (540.0, 560.0)
    sc = Scenario(map="default", obstacles=6, kappa=5.0, start=(40.0, 40.0), goal=(300.0, 300.0),
                  goal_changes=(GoalChange(later, step=10),))
    for seed in range(20):
        env = SimEnvironment(sc.with_overrides(seed=seed))
        gaps = np.linalg.norm(env.balls - np.array(later), axis=1)
        assert np.all(gaps >= model.BALL_RADIUS + model.GOAL_BALL_GAP)
