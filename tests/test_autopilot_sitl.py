"""The shipped model drives a real autopilot SITL beside the perception component (``qnav bench autopilot``'s
harness): ArduPilot Rover where ``QNAV_ARDUPILOT_SITL=path/to/ardurover`` is given, PX4 SIH rover where
``QNAV_PX4_SITL=path/to/px4`` is. Skipped otherwise (never in CI's way): the autopilots are built outside the
repository (docs/runtime.md). The `qnav sim --no-world` stand-in needs none: its test always runs.

Each drive: the vehicle repositioned to a start, six balls (static, or moving at the trained ratio), the
runtime engaging the autopilot itself; asserted: the goal reached, the vehicle left holding and still.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import pytest
from _runtime_helpers import model_path
from qnav.bench import autopilot as ap
from qnav.link.protocol import mavlink
from qnav.runtime.run_cli import load_onnx_policy

ARDUPILOT = os.environ.get("QNAV_ARDUPILOT_SITL")
PX4 = os.environ.get("QNAV_PX4_SITL")


def _session(kind: str, binary: str, tmp_path: Path):
    frame, origin = ap.session_frame()
    autopilot = ap.AUTOPILOTS[kind](Path(binary), tmp_path / "sitl")
    autopilot.start()
    try:
        control = ap.Control(autopilot.control_url, frame)
    except BaseException:
        autopilot.stop()
        raise
    return autopilot, control, origin


#: Two static drives and one with moving balls, driven with the vehicle guard. The bench measures the rate
#: (docs/benchmarks.md, "Real autopilots"); these assert behaviour, so they are drives with room around their
#: paths: ArduPilot's the first two static and the first moving scenario (seeds from 1000), PX4's three of the
#: bench's 30 (20 static, 10 moving) that reached the goal in every PX4 run.
PX4_TEST_DRIVES = (2, 4, 22)
#: After a goal PX4's rover loiters (AUTO.LOITER) and may still be moving seconds later (1.4 m in the last second of
#: drive 2 in one 30-drive run): it must stay near where the drive ended — within 3.6 m in every drive of that run.
PX4_LOITER_M = 5.0


def _test_scenarios(kind: str) -> list:
    if kind == "px4":
        scenarios = ap.drive_scenarios(20, 10, 6, 1000, 5.0, ap.START_CLEARANCE_M / 0.1)
        return [scenarios[i] for i in PX4_TEST_DRIVES]
    return ap.drive_scenarios(2, 1, 6, 1000, 5.0, ap.START_CLEARANCE_M / 0.1)


def _vehicle_guard(kind: str) -> dict:
    """The runtime's planner for the autopilot's car, as `qnav bench autopilot` drives it by default: the
    vehicle guard on the autopilot's fitted set at its cruise speed."""
    from qnav.bench.autopilot_sitl import PX4_SPEED_LIM_MS, ROVER_WP_SPEED_MS

    return {"vehicle_guard": kind, "vehicle_speed_ms": PX4_SPEED_LIM_MS if kind == "px4" else ROVER_WP_SPEED_MS}


def _drives_reach_their_goals(kind: str, binary: str, tmp_path: Path) -> None:
    policy = load_onnx_policy(str(model_path()))
    autopilot, control, origin = _session(kind, binary, tmp_path)
    try:
        for d in _test_scenarios(kind):
            ap.run_drive(policy, autopilot, control, d, origin, 900, guard=_vehicle_guard(kind))
            assert d.outcome == "goal" and d.world_outcome == "goal", (d.index, d.outcome, d.notes)
            if kind == "px4":  # AUTO.LOITER, PX4's hold for a rover, may go on manoeuvring about its loiter point
                assert d.mode_after_end == "AUTO.LOITER" and d.moved_after_end_m < PX4_LOITER_M, d.index
            else:
                assert d.moved_last_second_m < ap.STILL_M and d.mode_after_end == "HOLD", d.index
    finally:
        control.close()
        autopilot.stop()


@pytest.mark.timeout(1800)
@pytest.mark.skipif(not ARDUPILOT, reason="set QNAV_ARDUPILOT_SITL=path/to/ardurover to drive ArduPilot Rover SITL")
def test_ardupilot_rover_drives_to_the_goal_with_static_and_moving_balls(tmp_path):
    _drives_reach_their_goals("ardupilot", ARDUPILOT, tmp_path)


@pytest.mark.timeout(1800)
@pytest.mark.skipif(not PX4, reason="set QNAV_PX4_SITL=path/to/px4 to drive PX4 SIH rover")
def test_px4_sih_rover_drives_to_the_goal_with_static_and_moving_balls(tmp_path):
    _drives_reach_their_goals("px4", PX4, tmp_path)


@pytest.mark.timeout(1800)
@pytest.mark.skipif(not PX4, reason="set QNAV_PX4_SITL=path/to/px4 to drive PX4 SIH rover")
def test_px4_takeover_and_link_loss_stop_the_runtime(tmp_path):
    """A pilot switching PX4 to AUTO.LOITER mid-drive ends the run (takeover, named as PX4 names it) and no
    setpoint follows; PX4 killed mid-drive ends the next one as link_lost."""
    policy = load_onnx_policy(str(model_path()))
    autopilot, control, origin = _session("px4", PX4, tmp_path)
    try:
        first, second = ap.drive_scenarios(2, 0, 6, 1100, 5.0, ap.START_CLEARANCE_M / 0.1)

        def take_over(p) -> None:
            if p.step == 30:
                control.set_mode(False)

        summary = ap.run_drive(policy, autopilot, control, first, origin, 900, progress=take_over)
        assert summary["outcome"] == "takeover" and "AUTO.LOITER" in summary["outcome_detail"]
        # PX4 keeps the pilot's mode, and its loiter keeps the rover near, not still (0.8 m in the last second once)
        assert first.mode_after_end == "AUTO.LOITER" and first.moved_after_end_m < PX4_LOITER_M, first.index

        def kill(p) -> None:
            if p.step == 30:
                autopilot.proc.kill()

        summary = ap.run_drive(policy, autopilot, control, second, origin, 900, progress=kill)
        assert summary["outcome"] == "link_lost" and summary["failsafes"]["stale_holds"] >= 1
    finally:
        control.close()
        autopilot.stop()


@pytest.mark.timeout(600)
@pytest.mark.skipif(not PX4, reason="set QNAV_PX4_SITL=path/to/px4 to drive PX4 SIH rover")
def test_a_model_for_another_scale_is_refused_beside_px4(tmp_path, capsys):
    """The perception component owns the SIM_* parameters, so the runtime's scale check runs beside PX4 too:
    one line, exit 2, and PX4 is never armed."""
    from qnav.cli.main import main
    from qnav.sim.perception import PerceptionConfig, PerceptionSim
    from test_runtime_errors import modified_model

    path = modified_model(tmp_path, px_to_m=0.2)
    autopilot, control, origin = _session("px4", PX4, tmp_path)
    try:
        d = ap.drive_scenarios(1, 0, 6, 1200, 5.0, ap.START_CLEARANCE_M / 0.1)[0]
        perception = PerceptionSim(PerceptionConfig(
            scenario=ap.scenario_of(d), vehicle=autopilot.perception_url, mavlink="udpin:127.0.0.1:0",
            map_origin_ned=origin)).start()
        try:
            url = f"udpout:127.0.0.1:{perception.endpoint.rsplit(':', 1)[1]}"
            code = main(["run", "--model", path, "--connect", url, "--map-origin-ned", str(origin[0]), str(origin[1]),
                         "--connect-timeout", "60", "--quiet"])
            err = capsys.readouterr().err.strip()
        finally:
            perception.stop()
        assert code == 2 and err.startswith("qnav run: error: ") and "m/px" in err and "\n" not in err
        control.poll(1.0)
        assert control.autopilot is not None and not control.armed
    finally:
        control.close()
        autopilot.stop()


@pytest.mark.timeout(600)
def test_the_qnav_sim_stand_in_serves_the_harness_and_is_reset_after_a_crash(tmp_path):
    """`--autopilot qnav-sim` (no binary): the harness repositions it and the runtime drives it beside the
    perception to an outcome; driven into its arena's wall it crashes, and the harness resets it before the next
    drive. (It checks the harness, not an autopilot: the chaos bench's stand-in.)"""
    from qnav.cli.main import main

    out = tmp_path / "bench"
    assert main(["bench", "autopilot", "--autopilot", "qnav-sim", "--static", "1", "--moving", "0", "--model",
                 str(model_path()), "--out-dir", str(out), "--quiet"]) == 0
    drives = json.loads((out / "drives.json").read_text())["drives"]
    assert len(drives) == 1 and drives[0]["outcome"] not in ("", "error") and drives[0]["steps"] > 0
    assert (out / "tlogs" / "drive-000.tlog").stat().st_size > 0
    autopilot = ap.AUTOPILOTS["qnav-sim"](None, tmp_path / "sitl")
    frame, _ = ap.session_frame(autopilot.map_origin_ned)
    autopilot.start()
    control = None
    try:
        control = ap.Control(autopilot.control_url, frame, tune=False)
        north, east = (float(v) for v in frame.to_ned(np.array([300.0, -100.0])))  # beyond the top wall
        deadline = time.monotonic() + 30.0
        while not control.crashed and time.monotonic() < deadline:
            control.set_mode(True)
            control.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            for _ in range(10):
                control.setpoint(north, east)
                control.poll(0.1)
        assert control.crashed
        autopilot.recover(control)
        assert not control.crashed
        control.goto((300.0, 200.0))  # drivable again
    finally:
        if control is not None:
            control.close()
        autopilot.stop()
