"""The vehicle as the runtime sees it and talks to it: what its messages said (:class:`VehicleState`) and what
the companion says to it — its own heartbeat, STATUSTEXT, and COMMAND_LONG with the COMMAND_ACK waited for
(:class:`Commander`)."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from qnav.link import protocol
from qnav.link.dialect import mavlink
from qnav.link.protocol import EventKind, RoverMode
from qnav.runtime.options import PX4_MAIN_OFFBOARD, SIM_PARAMS
from qnav.runtime.telemetry import finite


# ------------------------------------------------------------------------------------------ vehicle
@dataclass
class VehicleState:
    """What the runtime knows about the vehicle from its HEARTBEAT, STATUSTEXT, PARAM_VALUE, EKF_STATUS_REPORT
    and AUTOPILOT_VERSION."""

    system_id: int = 0
    component_id: int = 0
    autopilot: int = 0
    mav_type: int = 0
    custom_mode: int = -1
    armed: bool = False
    heartbeat_wall: float = -math.inf
    heartbeats: int = 0
    ekf_flags: int | None = None
    #: Components whose AUTOPILOT_VERSION arrived (the vehicle's, a perception component's).
    versions_seen: set[int] = field(default_factory=set)
    #: Map content hash prefix (16 hex digits) from AUTOPILOT_VERSION.uid2 (qnav sim, vehicle or perception
    #: component); None: not told.
    map_hash: str | None = None
    #: qnav sim's parameters (:data:`~qnav.runtime.options.SIM_PARAMS`) as answered; a real autopilot has none.
    params: dict[str, float] = field(default_factory=dict)
    #: qnav's parameters came from a perception component (then its AUTOPILOT_VERSION names the map).
    params_from_perception: bool = False
    texts: list[str] = field(default_factory=list)
    events: list[tuple[str, str]] = field(default_factory=list)

    @property
    def is_px4(self) -> bool:
        return self.autopilot == mavlink.MAV_AUTOPILOT_PX4

    @property
    def known(self) -> bool:
        return self.heartbeats > 0

    def in_offboard_mode(self) -> bool:
        """GUIDED (ArduPilot) or OFFBOARD (PX4)."""
        if self.is_px4:
            return (self.custom_mode >> 16) & 0xFF == PX4_MAIN_OFFBOARD
        return self.custom_mode == RoverMode.GUIDED

    def on_heartbeat(self, msg) -> bool:
        """A HEARTBEAT; True when it is the vehicle's (the first one whose autopilot is not
        MAV_AUTOPILOT_INVALID and that is no GCS or companion names the vehicle)."""
        if not self.known:
            if msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID or msg.type in (
                mavlink.MAV_TYPE_GCS,
                mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
            ):
                return False
            self.system_id, self.component_id = msg.get_srcSystem(), msg.get_srcComponent()
            self.autopilot, self.mav_type = int(msg.autopilot), int(msg.type)
        elif (msg.get_srcSystem(), msg.get_srcComponent()) != (self.system_id, self.component_id):
            return False
        self.heartbeats += 1
        self.heartbeat_wall = time.monotonic()
        self.custom_mode = int(msg.custom_mode)
        self.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        return True

    def on_statustext(self, msg) -> tuple[EventKind, str] | None:
        """A STATUSTEXT of the vehicle's system, kept; the qnav sim event it reports, if it is one."""
        text = msg.text.decode(errors="replace") if isinstance(msg.text, bytes) else str(msg.text)
        text = text.rstrip("\x00")
        self.texts.append(text)
        del self.texts[:-50]
        event = protocol.parse_event(text)
        if event is None:
            return None
        kind, detail = event
        self.events.append((kind.name, detail))
        return kind, detail

    def on_param(self, msg, src_comp: int) -> None:
        """A PARAM_VALUE (qnav sim's answer to the check's questions)."""
        name = (
            msg.param_id.rstrip("\x00")
            if isinstance(msg.param_id, str)
            else msg.param_id.decode(errors="replace").rstrip("\x00")
        )
        if finite(msg.param_value):
            self.params[name] = float(msg.param_value)
            if src_comp == protocol.PERCEPTION_COMPONENT_ID and name in SIM_PARAMS:
                self.params_from_perception = True

    def on_version(self, msg, src_comp: int) -> None:
        """An AUTOPILOT_VERSION of the vehicle or of a perception component (qnav sim names its map in uid2)."""
        if src_comp not in (self.component_id, protocol.PERCEPTION_COMPONENT_ID):
            return
        self.versions_seen.add(src_comp)
        tag = protocol.decode_map_uid2(msg.uid2)
        if tag is not None:
            self.map_hash = tag


# ------------------------------------------------------------------------------------------ commands
class Commander:
    """What the companion sends the vehicle besides setpoints: its HEARTBEAT, STATUSTEXT, and COMMAND_LONG.

    ``poll(timeout)`` and ``tick()`` receive (and handle) messages and run the timers: a command waiting for its
    COMMAND_ACK keeps the link alive through them. Only the acks being waited for are kept, so a peer cannot
    grow the table."""

    def __init__(self, link, vehicle: VehicleState, timeout_s: float,
                 poll: Callable[[float], None], tick: Callable[[], None]):
        self.link = link
        self.vehicle = vehicle
        self.timeout_s = timeout_s
        self.poll, self.tick = poll, tick
        #: When the companion's own HEARTBEAT last went out (monotonic s).
        self.last_heartbeat_out = -math.inf
        #: COMMAND_ACK results by (component, command), kept only for the commands being waited for.
        self._results: dict[tuple[int, int], int] = {}
        self._awaited: set[tuple[int, int]] = set()

    def heartbeat(self) -> None:
        self.last_heartbeat_out = time.monotonic()
        mav = self.link.encoder
        self.link.send_one(
            mav.heartbeat_encode(
                mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                mavlink.MAV_AUTOPILOT_INVALID,
                0,
                0,
                mavlink.MAV_STATE_ACTIVE,
            )
        )

    def statustext(self, severity: int, text: str) -> None:
        self.link.send_one(self.link.encoder.statustext_encode(severity, text[: protocol.STATUSTEXT_MAX].encode()))

    def send(self, component: int, command: int, *params: float, confirmation: int = 0) -> tuple[int, int]:
        """COMMAND_LONG to a component of the vehicle's system; returns the key its COMMAND_ACK is kept under."""
        key = (component, command)
        self._awaited.add(key)
        self._results.pop(key, None)
        p = [*params, *([0.0] * (7 - len(params)))]
        self.link.send_one(
            self.link.encoder.command_long_encode(self.vehicle.system_id, component, command, confirmation, *p)
        )
        return key

    def on_ack(self, msg, src_comp: int) -> None:
        """A COMMAND_ACK: kept when its command is waited for and it is addressed to this companion."""
        key = (src_comp, int(msg.command))
        if key in self._awaited and protocol.targets_us(msg, self.link.system_id, self.link.component_id):
            self._results[key] = int(msg.result)

    def result(self, component: int, command: int) -> int | None:
        """The COMMAND_ACK result that came for a command sent and not yet forgotten (None: none yet)."""
        return self._results.get((component, command))

    def forget(self, component: int, command: int) -> None:
        """Stop waiting for a command's COMMAND_ACK and drop any that came."""
        self._awaited.discard((component, command))
        self._results.pop((component, command), None)

    def command(self, command: int, *params: float, timeout: float | None = None, tries: int = 3) -> int | None:
        """COMMAND_LONG to the vehicle; its COMMAND_ACK result (None: no answer in time, after ``tries``)."""
        v = self.vehicle
        wait = self.timeout_s if timeout is None else timeout
        for attempt in range(tries):
            key = self.send(v.component_id, command, *params, confirmation=attempt)
            deadline = time.monotonic() + wait
            while time.monotonic() < deadline:
                self.poll(min(0.05, deadline - time.monotonic()))
                self.tick()
                if key in self._results:
                    self._awaited.discard(key)
                    return self._results.pop(key)
        self._awaited.discard((v.component_id, command))
        return None

    def set_mode(self, custom_mode: int, sub_mode: int = 0, **wait) -> int | None:
        """DO_SET_MODE, its COMMAND_ACK waited for; ``wait``: :meth:`command`'s ``timeout`` and ``tries``."""
        flag = float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
        return self.command(mavlink.MAV_CMD_DO_SET_MODE, flag, float(custom_mode), float(sub_mode), **wait)

    def send_set_mode(self, custom_mode: int, sub_mode: int = 0) -> None:
        """DO_SET_MODE once, its COMMAND_ACK not waited for."""
        flag = float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
        self.send(self.vehicle.component_id, mavlink.MAV_CMD_DO_SET_MODE, flag, float(custom_mode), float(sub_mode))


def result_name(result: int | None) -> str:
    if result is None:
        return "no COMMAND_ACK"
    entry = mavlink.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else f"result {result}"
