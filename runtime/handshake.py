"""The companion's side of the vehicle handshake: heartbeats, commands and their ACKs, modes, arming, the
parameter and version questions that decide whether the model fits the vehicle, a GCS's goal messages and the
rate-limited refusal notices (:class:`VehicleHandshake`, a base of :class:`qnav.runtime.companion.Companion`)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

from qnav.core import state as S
from qnav.core.bounds import CORE
from qnav.core.errors import QnavError
from qnav.core.model_metadata import ModelMetadataError
from qnav.link import protocol
from qnav.link.dialect import mavlink
from qnav.link.protocol import EventKind, RoverMode
from qnav.runtime.options import (
    EKF_POSITION_FLAGS,
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    PX4_SUB_LOITER,
    SIM_PARAMS,
    STREAM_REQUESTS,
    RunError,
)
from qnav.runtime.step import StepPlanner
from qnav.runtime.telemetry import finite

#: After SIGINT/SIGTERM the end's HOLD is sent once and its ack waited for at most this long (s), so that the
#: process ends within a second even when nobody answers (docs/runtime.md, What a run does: Stop).
INTERRUPT_HOLD_WAIT_S = 0.5
#: qnav sim's parameters the runtime takes, and the bound (core/bounds.py) each value must be inside.
_PARAM_BOUNDS = (("SIM_SCALE", "scale_m_per_px"), ("SIM_D_MAX", "d_max_px"), ("SIM_GOAL_RADIUS", "goal_radius_px"))


# ------------------------------------------------------------------------------------------ vehicle
@dataclass
class VehicleState:
    """What the runtime knows about the vehicle from its HEARTBEAT and STATUSTEXT."""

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


class VehicleHandshake:
    """Talking to the vehicle: the parts of :class:`~qnav.runtime.companion.Companion` that connect, check,
    command and engage (they share the companion's link, options and vehicle state)."""

    def _on_heartbeat(self, msg) -> None:
        v = self.vehicle
        if not v.known:
            if msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID or msg.type in (
                mavlink.MAV_TYPE_GCS,
                mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
            ):
                return
            v.system_id, v.component_id = msg.get_srcSystem(), msg.get_srcComponent()
            v.autopilot, v.mav_type = int(msg.autopilot), int(msg.type)
        elif (msg.get_srcSystem(), msg.get_srcComponent()) != (v.system_id, v.component_id):
            return
        v.heartbeats += 1
        v.heartbeat_wall = time.monotonic()
        v.custom_mode = int(msg.custom_mode)
        v.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        if self.engaged:
            if not v.in_offboard_mode():
                self._left_mode = True
            if not v.armed:
                self._disarmed = True

    def _on_statustext(self, msg) -> None:
        text = msg.text.decode(errors="replace") if isinstance(msg.text, bytes) else str(msg.text)
        text = text.rstrip("\x00")
        v = self.vehicle
        v.texts.append(text)
        del v.texts[:-50]
        event = protocol.parse_event(text)
        if event is None:
            return
        kind, detail = event
        v.events.append((kind.name, detail))
        if not self.engaged:
            return
        if kind is EventKind.GOAL_REACHED:
            self._goal_event = True
        elif kind is EventKind.COLLISION:
            self._end_events.append(("collision", detail))
        elif kind is EventKind.TIMEOUT:
            self._end_events.append(("timeout", detail))
        elif kind is EventKind.GOAL_CHANGED:
            self._goal_event = False
        elif kind is EventKind.MODE and detail != RoverMode.GUIDED.name and not v.is_px4:
            self._left_mode = True  # qnav sim says so before its next 1 Hz HEARTBEAT would

    def _heartbeat(self) -> None:
        self._last_heartbeat_out = time.monotonic()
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

    def _statustext(self, severity: int, text: str) -> None:
        self.link.send_one(self.link.encoder.statustext_encode(severity, text[: protocol.STATUSTEXT_MAX].encode()))

    def _on_goal_message(self, msg) -> None:
        """A goal from a GCS: SET_POSITION_TARGET_LOCAL_NED addressed to this companion (docs/runtime.md)."""
        if msg.target_component != self.link.component_id or msg.target_system not in (
            0,
            self.link.system_id,
        ):
            return
        if msg.coordinate_frame != mavlink.MAV_FRAME_LOCAL_NED or not (finite(msg.x) and finite(msg.y)):
            self.telemetry._count("goal_message_invalid")
            return
        x, y = self.telemetry.fast.to_px(float(msg.x), float(msg.y))
        if not (0 <= x <= self.telemetry.width and 0 <= y <= self.telemetry.height):
            self.telemetry._count("goal_message_outside_arena")
            self._notice("goal outside the map", mavlink.MAV_SEVERITY_WARNING, "qnav: goal outside the map, ignored")
            return
        self._set_goal((x, y), "gcs")
        self._statustext(mavlink.MAV_SEVERITY_NOTICE, f"qnav: new goal N {msg.x:.1f} E {msg.y:.1f}")

    def _notice(self, kind: str, severity: int, text: str) -> None:
        """A refusal's STATUSTEXT, when its kind's is due (:mod:`qnav.link.notices`: one per kind and second)."""
        if self.notices.due(kind):
            self._statustext(severity, text)
            self.notices.settle()

    def _send_command(self, component: int, command: int, *params: float, confirmation: int = 0) -> tuple[int, int]:
        """COMMAND_LONG to a component of the vehicle's system; returns the key its COMMAND_ACK is kept under
        (only acks being waited for are kept: a peer cannot grow the table)."""
        key = (component, command)
        self._awaited_acks.add(key)
        self._pending_acks.pop(key, None)
        p = [*params, *([0.0] * (7 - len(params)))]
        self.link.send_one(
            self.link.encoder.command_long_encode(self.vehicle.system_id, component, command, confirmation, *p)
        )
        return key

    def _command(self, command: int, *params: float, timeout: float | None = None, tries: int = 3) -> int | None:
        """COMMAND_LONG to the vehicle; its COMMAND_ACK result (None: no answer in time, after ``tries``)."""
        v = self.vehicle
        wait = self.options.command_timeout_s if timeout is None else timeout
        for attempt in range(tries):
            key = self._send_command(v.component_id, command, *params, confirmation=attempt)
            deadline = time.monotonic() + wait
            while time.monotonic() < deadline:
                self._poll(min(0.05, deadline - time.monotonic()))
                self._timers()
                if key in self._pending_acks:
                    self._awaited_acks.discard(key)
                    return self._pending_acks.pop(key)
        self._awaited_acks.discard((v.component_id, command))
        return None

    def _set_mode(self, custom_mode: int, sub_mode: int = 0, **wait) -> int | None:
        """DO_SET_MODE; ``wait``: :meth:`_command`'s ``timeout`` and ``tries``."""
        flag = float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
        return self._command(mavlink.MAV_CMD_DO_SET_MODE, flag, float(custom_mode), float(sub_mode), **wait)

    def _command_hold(self) -> None:
        """Leave the vehicle holding position (HOLD on ArduPilot, AUTO.LOITER on PX4)."""
        v = self.vehicle
        if not v.known:
            return
        mode = (PX4_MAIN_AUTO, PX4_SUB_LOITER) if v.is_px4 else (int(RoverMode.HOLD), 0)
        try:
            if self.outcome == "link_lost":  # nobody may answer: say it once, do not wait
                flag = float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
                self._send_command(v.component_id, mavlink.MAV_CMD_DO_SET_MODE, flag, float(mode[0]), float(mode[1]))
            elif self.outcome == "interrupted":  # someone wants the process to end: one try, a short wait
                wait = min(self.options.command_timeout_s, INTERRUPT_HOLD_WAIT_S)
                self.hold_result = self._set_mode(*mode, timeout=wait, tries=1)
            else:
                self.hold_result = self._set_mode(*mode)
        except (KeyboardInterrupt, OSError):
            pass

    def _connect(self) -> None:
        deadline = time.monotonic() + self.options.connect_timeout_s
        while not self.vehicle.known:
            if time.monotonic() > deadline:
                raise RunError(
                    f"no vehicle heartbeat on {self.link.url} within {self.options.connect_timeout_s:g} s "
                    f"(is the vehicle running, and is the connection string right?)"
                )
            self._timers()
            self._poll(min(0.1, max(0.0, deadline - time.monotonic())))
        v = self.vehicle
        if v.autopilot not in (mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, mavlink.MAV_AUTOPILOT_PX4):
            raise RunError(
                f"vehicle {v.system_id}/{v.component_id} runs autopilot type {v.autopilot}: "
                f"only ArduPilot and PX4 are supported"
            )
        from qnav.link.packers import SetpointPacker

        self._packer = SetpointPacker(
            self.link.encoder,
            v.system_id,
            v.component_id,
            mavlink.MAV_FRAME_LOCAL_NED,
            protocol.SETPOINT_TYPE_MASK,
        )
        self.planner = StepPlanner(
            self.runner, self.guard, self.moves, self.telemetry.fast, self._packer, self.budget_ns
        )

    def _version_components(self) -> list[int]:
        """Who is asked for AUTOPILOT_VERSION: the vehicle, and the perception component (it owns the map)."""
        return [self.vehicle.component_id, protocol.PERCEPTION_COMPONENT_ID]

    def _request_autopilot_version(self) -> None:
        """MAV_CMD_REQUEST_MESSAGE AUTOPILOT_VERSION to the vehicle and to a perception component, if one is
        there (their acks and replies come via _poll)."""
        for component in self._version_components():
            self._send_command(component, mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)

    def _version_pending(self) -> bool:
        """True while an AUTOPILOT_VERSION that matters may still come: the vehicle's, and the perception's once
        the perception is known to be there (it answered a parameter)."""
        wanted = [self.vehicle.component_id]
        if self.params_from_perception:
            wanted.append(protocol.PERCEPTION_COMPONENT_ID)
        for component in wanted:
            ack = self._pending_acks.get((component, mavlink.MAV_CMD_REQUEST_MESSAGE))
            if component not in self.vehicle.versions_seen and (ack is None or ack == mavlink.MAV_RESULT_ACCEPTED):
                return True
        return False

    def _check_vehicle_map(self) -> None:
        """Refuse a model trained for another map than the one the vehicle names (qnav sim's uid2 tag)."""
        theirs = self.vehicle.map_hash
        if theirs is None:
            return
        self.meta.check_fits(map_hash=theirs, source=str(self.policy.path), map_name=_builtin_map_name(theirs))

    def _query_vehicle(self) -> None:
        """Read qnav sim's parameters and map tag if the vehicle has them; refuse a model that does not fit."""
        v = self.vehicle
        for name in SIM_PARAMS:
            self.link.send_one(self.link.encoder.param_request_read_encode(v.system_id, 0, name.encode(), -1))
        self._request_autopilot_version()
        retried = False
        deadline = time.monotonic() + self.options.param_timeout_s
        while True:
            if all(n in self.vehicle_params for n in SIM_PARAMS) and not self._version_pending():
                break
            if time.monotonic() >= deadline:
                # qnav sim (it has SIM_LOCKSTEP) always answers: one lost reply gets one more request.
                if retried or "SIM_LOCKSTEP" not in self.vehicle_params or not self._version_pending():
                    break
                retried = True
                self._request_autopilot_version()
                deadline = time.monotonic() + self.options.param_timeout_s
            self._poll(min(0.05, max(0.0, deadline - time.monotonic())))
        for component in self._version_components():
            self._awaited_acks.discard((component, mavlink.MAV_CMD_REQUEST_MESSAGE))
            self._pending_acks.pop((component, mavlink.MAV_CMD_REQUEST_MESSAGE), None)
        self._check_vehicle_map()
        params = self.vehicle_params
        for name, bound in _PARAM_BOUNDS:  # the same ranges the sim's world has (core/bounds.py)
            if name in params:
                CORE.check(bound, params[name], f"the vehicle's {name}", RunError)
        meta = self.meta
        scale = params.get("SIM_SCALE")
        if scale is not None and abs(scale - meta.px_to_m) > 1e-6 * meta.px_to_m:  # a float32 parameter
            meta.check_fits(px_to_m=scale, source=str(self.policy.path))
        if "SIM_D_MAX" in params and abs(params["SIM_D_MAX"] - meta.d_max) > 1e-3:
            raise ModelMetadataError(
                f"{self.policy.path}: model was trained with range sensors of {meta.d_max:g} px, "
                f"the vehicle's reach {params['SIM_D_MAX']:g} px"
            )
        if "SIM_GOAL_RADIUS" in params:
            self.goal_radius = params["SIM_GOAL_RADIUS"]
        if self.options.lockstep is None:
            self.lockstep = params.get("SIM_LOCKSTEP", 0.0) == 1.0
        if v.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA and "SIM_LOCKSTEP" not in params:
            # A real ArduPilot streams only what was asked for (SRn_* rates may be 0 on this port):
            # positions at the step rate, EKF status to know when arming makes sense.
            for msg_id, interval_us in STREAM_REQUESTS:
                msg = self.link.encoder.command_long_encode(
                    v.system_id,
                    v.component_id,
                    mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                    0,
                    msg_id,
                    interval_us,
                    0,
                    0,
                    0,
                    0,
                    0,
                )
                self.link.send_one(msg)

    def _engage(self) -> None:
        v = self.vehicle
        if v.is_px4:
            end = time.monotonic() + 1.0  # PX4 wants a setpoint stream before OFFBOARD
            while time.monotonic() < end:
                frame = self._send_setpoint(self.telemetry.time_ms, self.telemetry.x, self.telemetry.y)
                if frame is not None:
                    self.link.log(frame)
                self._poll(0.05)
                self._timers()
        if not v.in_offboard_mode():
            result = self._set_mode(PX4_MAIN_OFFBOARD if v.is_px4 else RoverMode.GUIDED)
            if result != mavlink.MAV_RESULT_ACCEPTED:
                raise RunError(f"vehicle refused {'OFFBOARD' if v.is_px4 else 'GUIDED'}: {result_name(result)}")
        if not v.armed:
            self._arm()
        v.custom_mode = (PX4_MAIN_OFFBOARD << 16) if v.is_px4 else int(RoverMode.GUIDED)
        v.armed = True
        self.engaged = True
        self.telemetry.position_wall = time.monotonic()
        # The first step uses the telemetry already here (in lockstep no new one comes before a setpoint).
        now_ns = time.perf_counter_ns()
        self._check_end()
        if self.outcome is None:
            self._step(now_ns, now_ns)

    def _arm(self) -> None:
        """Arm, retrying while the autopilot is not ready (ArduPilot: EKF converging, pre-arm checks)."""
        deadline = time.monotonic() + self.options.arm_timeout_s
        last = None
        while True:
            v = self.vehicle
            ekf_ok = v.ekf_flags is None or (v.ekf_flags & EKF_POSITION_FLAGS) != 0
            if ekf_ok:
                last = self._command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
                if last == mavlink.MAV_RESULT_ACCEPTED:
                    return
            if time.monotonic() > deadline:
                why = "EKF has no position yet" if not ekf_ok else result_name(last)
                hint = f" (vehicle says: {v.texts[-1]})" if v.texts else ""
                raise RunError(f"vehicle did not arm within {self.options.arm_timeout_s:g} s: {why}{hint}")
            end = time.monotonic() + 1.0
            while time.monotonic() < end:
                self._poll(0.05)
                self._timers()


def obstacle_notice(tracked: int, trained: int) -> str:
    """The one line a run prints when the world holds more obstacles than the model was trained with."""
    slots = S.N_OBSTACLE_SLOTS
    beyond = f"; the nearest {slots} fill the state" if tracked > slots else ""
    return (f"note: {tracked} obstacles tracked, the model was trained with at most {trained}{beyond} "
            "(input it never saw in training)")


def _builtin_map_name(hash_prefix: str) -> str | None:
    """Name of the built-in map whose content hash starts with ``hash_prefix`` (None: none does)."""
    from qnav.core.maps import builtin_map_names, load_map

    try:
        for name in builtin_map_names():
            if load_map(name).hash.startswith(hash_prefix):
                return name
    except (QnavError, OSError):
        return None
    return None


def result_name(result: int | None) -> str:
    if result is None:
        return "no COMMAND_ACK"
    entry = mavlink.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else f"result {result}"
