"""A small pymavlink client for the SITL tests: raw UDP on loopback, decoding with pymavlink.

It is deliberately independent of the sim's own receive path (plain ``MAVLink.parse_buffer`` per
datagram), keeps every message it received in :attr:`SimClient.history`, and knows the lockstep rule:
LOCAL_POSITION_NED with time T closes the telemetry of step T.
"""

from __future__ import annotations

import socket
import time
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from qnav.link import signing

LOCAL_NED = mavlink.MAV_FRAME_LOCAL_NED
POSITION_MASK = 0x0DF8


@dataclass
class StepData:
    """The telemetry of one step, as a client sees it."""

    time_ms: int
    lpn: object
    ranges_cm: dict[int, int] = field(default_factory=dict)
    obstacles: dict[int, tuple[float, float]] = field(default_factory=dict)
    goal: object | None = None
    texts: list[str] = field(default_factory=list)

    @property
    def ne(self) -> np.ndarray:
        return np.array([self.lpn.x, self.lpn.y], dtype=np.float64)


class SimClient:
    """GCS/companion stand-in talking to a sim endpoint on 127.0.0.1:port."""

    def __init__(
        self,
        port: int,
        sysid: int = 255,
        compid: int = 190,
        key: bytes | None = None,
        link_id: int = 1,
        host: str = "127.0.0.1",
        receive_times: bool = False,
    ):
        """``receive_times``: stamp each message with its datagram's kernel receive time (``msg._received``,
        UNIX s), what the notice counts of ``qnav bench hostile`` go by."""
        self.addr = (host, port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        self.receive_times = receive_times
        if receive_times:
            from qnav.bench.hostile_notices import receive_times as stamp

            stamp(self.sock)
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        if key is not None:
            signing.configure_outgoing(self.mav, key, link_id)
        self.history: list = []
        self.sent_frames: list[bytes] = []
        self._queue: list = []
        self.last_step_ms = -1

    def close(self) -> None:
        self.sock.close()

    # ------------------------------------------------------------------------------------ send
    def pack(self, msg) -> bytes:
        frame = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return frame

    def send(self, msg) -> bytes:
        frame = self.pack(msg)
        self.sock.sendto(frame, self.addr)
        self.sent_frames.append(frame)
        return frame

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.addr)

    def heartbeat(self) -> None:
        self.send(self.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0))

    def command(
        self, command: int, *params: float, target=(1, 1), timeout: float = 5.0, use_int: bool = False
    ):
        p = [*params, *([0.0] * (7 - len(params)))]
        if use_int:
            msg = self.mav.command_int_encode(
                target[0], target[1], 0, command, 0, 0, p[0], p[1], p[2], p[3], int(p[4]), int(p[5]), p[6]
            )
        else:
            msg = self.mav.command_long_encode(target[0], target[1], command, 0, *p)
        self.send(msg)
        return self.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == command, timeout)

    def arm(self):
        return self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)

    def guided(self):
        return self.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 15)

    def setpoint(
        self, north: float, east: float, mask: int = POSITION_MASK, frame: int = LOCAL_NED, target=(1, 1)
    ) -> bytes:
        return self.send(
            self.mav.set_position_target_local_ned_encode(
                0, target[0], target[1], frame, mask, north, east, 0.0, 0, 0, 0, 0, 0, 0, 0, 0
            )
        )

    # --------------------------------------------------------------------------------- receive
    def _read(self, timeout: float) -> list:
        self.sock.settimeout(max(timeout, 1e-4))
        try:
            if self.receive_times:
                from qnav.bench.hostile_notices import recv_stamped

                data, received = recv_stamped(self.sock)
            else:
                data, _ = self.sock.recvfrom(65536)
        except TimeoutError:
            return []
        parser = mavlink.MAVLink(None)
        msgs = parser.parse_buffer(data) or []
        if self.receive_times:
            for m in msgs:
                m._received = received if received is not None else time.time()
        self.history.extend(msgs)
        return msgs

    def wait(self, predicate, timeout: float = 5.0):
        """First message (new or queued) matching ``predicate``; raises AssertionError on timeout."""
        for i, m in enumerate(self._queue):
            if predicate(m):
                del self._queue[: i + 1]
                return m
        self._queue.clear()
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError("timed out waiting for a message")
            msgs = self._read(left)
            for i, m in enumerate(msgs):
                if predicate(m):
                    self._queue.extend(msgs[i + 1 :])
                    return m

    def sync(self, timeout: float = 10.0) -> None:
        """Wait until the sim has handled everything sent before: a command's ACK comes back after the replies
        to all earlier messages (one socket each way, handled in order). No fixed wait, so machine load
        cannot make a test miss a message."""
        self.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, timeout=timeout)

    def drain(self, seconds: float = 0.05) -> list:
        out = list(self._queue)
        self._queue.clear()
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            out.extend(self._read(deadline - time.monotonic()))
        return out

    def collect_step(self, timeout: float = 5.0, after_ms: int | None = None) -> StepData:
        """Read until a LOCAL_POSITION_NED newer than ``after_ms`` (default: the last step seen)."""
        after = self.last_step_ms if after_ms is None else after_ms
        texts: list[str] = []
        world: dict[int, list] = {}
        pending = list(self._queue)
        self._queue.clear()
        deadline = time.monotonic() + timeout
        while True:
            for i, m in enumerate(pending):
                kind = m.get_type()
                if kind == "STATUSTEXT":
                    texts.append(m.text)
                elif kind in ("DISTANCE_SENSOR", "OBSTACLE_DISTANCE_3D"):
                    world.setdefault(m.time_boot_ms, []).append(m)
                elif kind == "DEBUG_VECT":
                    world.setdefault(m.time_usec // 1000, []).append(m)
                elif kind == "LOCAL_POSITION_NED" and m.time_boot_ms > after:
                    self._queue.extend(pending[i + 1 :])
                    self.last_step_ms = m.time_boot_ms
                    return self._assemble(m, world.get(m.time_boot_ms, []), texts)
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"no LOCAL_POSITION_NED after {after} ms")
            pending = self._read(left)

    @staticmethod
    def _assemble(lpn, world: list, texts: list[str]) -> StepData:
        step = StepData(lpn.time_boot_ms, lpn, texts=texts)
        for m in world:
            kind = m.get_type()
            if kind == "DISTANCE_SENSOR":
                step.ranges_cm[m.id] = m.current_distance
            elif kind == "OBSTACLE_DISTANCE_3D":
                step.obstacles[m.obstacle_id] = (m.x, m.y)
            else:
                step.goal = m
        return step

    def step_to(self, north: float, east: float, timeout: float = 5.0, **kw) -> StepData:
        """Lockstep: send one setpoint and return the telemetry of the step it caused."""
        self.setpoint(north, east, **kw)
        return self.collect_step(timeout)

    def texts(self) -> list[str]:
        return [m.text for m in self.history if m.get_type() == "STATUSTEXT"]
