"""A real MAVProxy (PyPI ``MAVProxy``) drives the SITL from a script, the way its users type at its prompt.

MAVProxy connects with ``udpout:`` to the sim's ``udpin`` endpoint on loopback, recognises an ArduPilot
Rover and is fed commands on its standard input: ``param set``, ``arm throttle``, ``mode guided``,
``position`` (SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_BODY_NED), ``guided forward`` (the same frame, x only)
and ``guided LAT LON ALT`` (MAV_CMD_DO_REPOSITION as COMMAND_INT). Each is checked where it lands: the
sim's own state.
"""

from __future__ import annotations

import queue
import re
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

pytest.importorskip("MAVProxy")

from qnav.core.frames import MapFrame
from qnav.link import protocol
from qnav.link.protocol import RoverMode
from qnav.sim.scenario import Scenario
from qnav.sim.sitl import SimConfig, VehicleSim

FRAME = MapFrame.for_map(600)


class MavproxyProcess:
    """MAVProxy as a child process: commands to its stdin, its output lines collected by a thread."""

    def __init__(self, master: str):
        self.proc = subprocess.Popen(
            [
                sys.executable, "-m", "MAVProxy.mavproxy", f"--master={master}", "--no-state",
                "--default-modules=mode,cmdlong,arm,param",
            ],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1,
        )
        self.lines: list[str] = []
        self._new: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip())
            self._new.put(line)

    def type(self, command: str) -> None:
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()

    @property
    def output(self) -> str:
        return "\n".join(self.lines)

    def close(self) -> None:
        try:
            self.proc.stdin.close()  # EOF at the prompt stops MAVProxy
            self.proc.wait(10)
        except (subprocess.TimeoutExpired, OSError):
            self.proc.kill()
            self.proc.wait(10)


def _until(predicate, timeout: float, what: str, mavproxy: MavproxyProcess):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}; MAVProxy said:\n{mavproxy.output}")


@pytest.mark.timeout(180)
def test_mavproxy_sets_a_param_arms_and_drives_by_position_guided_forward_and_reposition():
    sc = Scenario(map="empty", obstacles=0, kappa=0.0, start=(300.0, 300.0), goal=(550.0, 50.0))
    sim = VehicleSim(SimConfig(scenario=sc, mavlink="udpin:127.0.0.1:0", speedup=2.0)).start()
    port = int(sim.endpoint.rsplit(":", 1)[1])
    mp = MavproxyProcess(f"udpout:127.0.0.1:{port}")
    start = np.array([300.0, 300.0])

    def at(px_target):
        return lambda: np.allclose(sim.snapshot()["pos_px"], px_target, atol=1e-3)

    try:
        _until(lambda: "Detected vehicle 1:1" in mp.output, 60.0, "MAVProxy to detect the vehicle", mp)
        # One-shot SET_POSITION_TARGETs are not a stream: switch the sim's offboard failsafe off, as an
        # ArduPilot user would set GUID_TIMEOUT.
        _until(lambda: re.search(r"Received \d+ parameters", mp.output), 60.0, "the parameter list", mp)
        mp.type("param set GUID_TIMEOUT 0")
        _until(lambda: sim.snapshot()["params"]["GUID_TIMEOUT"] == 0.0, 30.0, "GUID_TIMEOUT 0", mp)
        mp.type("arm throttle")
        _until(lambda: sim.snapshot()["armed"], 30.0, "armed", mp)
        mp.type("mode guided")
        _until(lambda: sim.snapshot()["mode"] == RoverMode.GUIDED, 30.0, "GUIDED", mp)
        _until(lambda: "Mode GUIDED" in mp.output, 30.0, "MAVProxy to see GUIDED", mp)

        # Facing north at the start: body x is north, body y east. 4 m right = 40 px east (+x in px).
        mp.type("position 0 4 0")
        _until(at(start + np.array([40.0, 0.0])), 30.0, "the vehicle 4 m to its right", mp)
        # Now facing east (its last move): forward 2 m is 20 px further east.
        mp.type("guided forward 2")
        _until(at(start + np.array([60.0, 0.0])), 30.0, "the vehicle 2 m ahead", mp)

        # guided LAT LON ALT → MAV_CMD_DO_REPOSITION (COMMAND_INT, degrees × 1e7).
        here = FRAME.to_ned(start + np.array([60.0, 0.0]))
        lat, lon = protocol.ned_to_lat_lon(protocol.DEFAULT_ORIGIN_LAT_LON_ALT, here[0] - 5.0, here[1] - 3.0)
        mp.type(f"guided {lat:.7f} {lon:.7f} 0")
        n, e = protocol.lat_lon_to_ned(
            protocol.DEFAULT_ORIGIN_LAT_LON_ALT, round(lat * 1e7) / 1e7, round(lon * 1e7) / 1e7
        )
        _until(at(FRAME.to_px(np.array([n, e]))), 30.0, "the vehicle at the reposition target", mp)
        _until(lambda: "DO_REPOSITION: ACCEPTED" in mp.output, 30.0, "DO_REPOSITION's ACK", mp)

        mp.type("mode hold")
        _until(lambda: sim.snapshot()["mode"] == RoverMode.HOLD, 30.0, "HOLD", mp)
        snap = sim.snapshot()
        assert snap["setpoints_accepted"] == 3 and not snap["setpoints_rejected"] and not snap["crashed"]
        assert "fence" not in mp.output.lower()  # SYS_STATUS claims no geofence
        assert "unsupported" not in mp.output.lower() and "FAILED" not in mp.output
        assert sim.snapshot()["handler_errors"] == 0
    finally:
        mp.close()
        sim.stop()
