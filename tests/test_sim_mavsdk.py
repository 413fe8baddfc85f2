"""A real MAVSDK client (PyPI ``mavsdk`` 4.x, the native C++ library) flies the SITL in GUIDED.

MAVSDK 4 links libmavsdk directly (no mavsdk_server process); it connects with ``udpout://`` to the
sim's ``udpin`` endpoint on loopback, recognises an ArduPilot Rover, and uses its Action/Offboard/
Telemetry plugins exactly as it would against ArduPilot: arm (MAV_CMD_COMPONENT_ARM_DISARM), offboard
start = DO_SET_MODE GUIDED, position setpoints streamed at 20 Hz, offboard stop = HOLD.
"""

from __future__ import annotations

import math
import time

import pytest

mavsdk = pytest.importorskip("mavsdk")

from mavsdk import Autopilot, ComponentType, Configuration, Mavsdk, Vehicle  # noqa: E402
from mavsdk.plugins.action import Action  # noqa: E402
from mavsdk.plugins.offboard import Offboard, PositionNedYaw  # noqa: E402
from mavsdk.plugins.telemetry import Telemetry  # noqa: E402
from qnav.link.protocol import RoverMode  # noqa: E402
from qnav.sim.scenario import Scenario  # noqa: E402
from qnav.sim.sitl import SimConfig, VehicleSim  # noqa: E402


def _until(predicate, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.mark.timeout(180)
def test_mavsdk_connects_arms_flies_offboard_and_sees_the_vehicle_arrive():
    sc = Scenario(map="empty", obstacles=0, kappa=0.0, start=(300.0, 300.0), goal=(550.0, 50.0))
    sim = VehicleSim(SimConfig(scenario=sc, mavlink="udpin:127.0.0.1:0", speedup=2.0, failsafe_timeout_s=2.0))
    sim.start()
    port = int(sim.endpoint.rsplit(":", 1)[1])
    drone = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        assert drone.add_any_connection(f"udpout://127.0.0.1:{port}") == mavsdk.ConnectionResult.SUCCESS
        system = drone.first_autopilot(20.0)
        assert system is not None, "MAVSDK did not discover the autopilot"
        assert system.autopilot_type() == Autopilot.ARDUPILOT
        assert system.vehicle_type() == Vehicle.ROVER
        telemetry, action, offboard = Telemetry(system), Action(system), Offboard(system)

        start = _until(lambda: telemetry.position_velocity_ned().position, 10.0, "a position")
        _until(
            lambda: abs(telemetry.position_velocity_ned().position.north_m - 30.0) < 1e-3, 10.0, "the start"
        )
        start = telemetry.position_velocity_ned().position
        assert (start.north_m, start.east_m) == pytest.approx((30.0, 30.0), abs=1e-3)
        # The health checks a ground station gates arming on, and a global position (GLOBAL_POSITION_INT).
        health = _until(lambda: (h := telemetry.health()).is_armable and h.is_global_position_ok and h, 10.0,
                        "an armable, globally positioned vehicle")
        assert health.is_gyrometer_calibration_ok and health.is_accelerometer_calibration_ok
        assert health.is_magnetometer_calibration_ok and health.is_home_position_ok
        position = _until(lambda: (p := telemetry.position()) and math.isfinite(p.latitude_deg) and p, 10.0,
                          "a finite global position")
        assert math.isfinite(position.longitude_deg) and math.isfinite(position.absolute_altitude_m)

        action.arm()
        _until(telemetry.armed, 10.0, "armed")
        target = PositionNedYaw(
            north_m=start.north_m + 6.0, east_m=start.east_m - 9.0, down_m=0.0, yaw_deg=0.0
        )
        offboard.set_position_ned(target)
        offboard.start()
        _until(lambda: sim.snapshot()["mode"] == RoverMode.GUIDED, 10.0, "GUIDED")

        def arrived():
            p = telemetry.position_velocity_ned().position
            return math.hypot(p.north_m - target.north_m, p.east_m - target.east_m) < 1e-3

        _until(arrived, 30.0, "arrival at the setpoint")
        snap = sim.snapshot()
        assert snap["armed"] and snap["setpoints_accepted"] > 0 and not snap["crashed"]
        assert snap["pos_px"] == pytest.approx([300.0 - 90.0, 300.0 - 60.0], abs=1e-3)

        offboard.stop()
        _until(lambda: sim.snapshot()["mode"] == RoverMode.HOLD, 10.0, "HOLD")
        action.disarm()
        _until(lambda: not telemetry.armed(), 10.0, "disarmed")
    finally:
        drone.destroy()
        sim.stop()
