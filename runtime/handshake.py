"""The companion's side of the vehicle handshake (:class:`Handshake`): connect, check that the model fits the
vehicle, engage (mode and arming) — the sequence before the first step (docs/runtime.md, "What a run does")."""

from __future__ import annotations

import time
from collections.abc import Callable

from qnav.core.bounds import CORE
from qnav.core.errors import QnavError
from qnav.core.model_metadata import ModelMetadata, ModelMetadataError
from qnav.link import protocol
from qnav.link.dialect import mavlink
from qnav.link.protocol import RoverMode
from qnav.runtime.options import (
    EKF_POSITION_FLAGS,
    PX4_MAIN_OFFBOARD,
    SIM_PARAMS,
    STREAM_REQUESTS,
    RunError,
    RunOptions,
)
from qnav.runtime.vehicle import Commander, VehicleState, result_name

#: qnav sim's parameters the runtime takes, and the bound (core/bounds.py) each value must be inside.
_PARAM_BOUNDS = (("SIM_SCALE", "scale_m_per_px"), ("SIM_D_MAX", "d_max_px"), ("SIM_GOAL_RADIUS", "goal_radius_px"))
_REQUEST_MESSAGE = mavlink.MAV_CMD_REQUEST_MESSAGE


class Handshake:
    """Connect, check, engage: the steps that talk to the vehicle before the loop.

    ``link`` sends; ``vehicle`` is what the received messages said (kept current by ``poll``); ``commands``
    sends the commands and waits for their acks; ``poll(timeout)`` receives and handles messages for up to
    ``timeout`` s, ``tick()`` runs the timers (the companion's heartbeat)."""

    def __init__(self, link, options: RunOptions, vehicle: VehicleState, commands: Commander,
                 poll: Callable[[float], None], tick: Callable[[], None]):
        self.link, self.options, self.vehicle, self.commands = link, options, vehicle, commands
        self.poll, self.tick = poll, tick

    def connect(self) -> None:
        """Heartbeat as a companion and wait for the vehicle's HEARTBEAT (ArduPilot or PX4 only)."""
        deadline = time.monotonic() + self.options.connect_timeout_s
        while not self.vehicle.known:
            if time.monotonic() > deadline:
                raise RunError(
                    f"no vehicle heartbeat on {self.link.url} within {self.options.connect_timeout_s:g} s "
                    f"(is the vehicle running, and is the connection string right?)"
                )
            self.tick()
            self.poll(min(0.1, max(0.0, deadline - time.monotonic())))
        v = self.vehicle
        if v.autopilot not in (mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, mavlink.MAV_AUTOPILOT_PX4):
            raise RunError(
                f"vehicle {v.system_id}/{v.component_id} runs autopilot type {v.autopilot}: "
                f"only ArduPilot and PX4 are supported"
            )

    def check(self, meta: ModelMetadata, model_path) -> None:
        """Ask for qnav sim's parameters and map tag (a real autopilot does not answer) and refuse a model that
        does not fit them; ask a real ArduPilot for the streams the loop needs. Nothing is armed, switched or
        set before this passed; the answers are in :attr:`VehicleState.params` and ``map_hash``."""
        v = self.vehicle
        params = v.params
        for name in SIM_PARAMS:
            self.link.send_one(self.link.encoder.param_request_read_encode(v.system_id, 0, name.encode(), -1))
        self._request_autopilot_version()
        retried = False
        deadline = time.monotonic() + self.options.param_timeout_s
        while True:
            if all(n in params for n in SIM_PARAMS) and not self._version_pending():
                break
            if time.monotonic() >= deadline:
                # qnav sim (it has SIM_LOCKSTEP) always answers: one lost reply gets one more request.
                if retried or "SIM_LOCKSTEP" not in params or not self._version_pending():
                    break
                retried = True
                self._request_autopilot_version()
                deadline = time.monotonic() + self.options.param_timeout_s
            self.poll(min(0.05, max(0.0, deadline - time.monotonic())))
        for component in self._version_components():
            self.commands.forget(component, _REQUEST_MESSAGE)
        _check_fits(meta, str(model_path), v)
        if v.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA and "SIM_LOCKSTEP" not in params:
            # A real ArduPilot streams only what was asked for (SRn_* rates may be 0 on this port):
            # positions at the step rate, EKF status to know when arming makes sense.
            for msg_id, interval_us in STREAM_REQUESTS:
                msg = self.link.encoder.command_long_encode(
                    v.system_id, v.component_id, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, interval_us,
                    0, 0, 0, 0, 0,
                )
                self.link.send_one(msg)

    def engage(self, send_hold: Callable[[], None]) -> None:
        """PX4: a second of hold setpoints (``send_hold``: one at the vehicle's position) before OFFBOARD;
        then GUIDED or OFFBOARD, then arm. A vehicle already in that mode and armed is left as it is."""
        v = self.vehicle
        if v.is_px4:
            end = time.monotonic() + 1.0  # PX4 wants a setpoint stream before OFFBOARD
            while time.monotonic() < end:
                send_hold()
                self.poll(0.05)
                self.tick()
        if not v.in_offboard_mode():
            result = self.commands.set_mode(PX4_MAIN_OFFBOARD if v.is_px4 else RoverMode.GUIDED)
            if result != mavlink.MAV_RESULT_ACCEPTED:
                raise RunError(f"vehicle refused {'OFFBOARD' if v.is_px4 else 'GUIDED'}: {result_name(result)}")
        if not v.armed:
            self._arm()
        v.custom_mode = (PX4_MAIN_OFFBOARD << 16) if v.is_px4 else int(RoverMode.GUIDED)
        v.armed = True

    def _arm(self) -> None:
        """Arm, retrying while the autopilot is not ready (ArduPilot: EKF converging, pre-arm checks)."""
        deadline = time.monotonic() + self.options.arm_timeout_s
        last = None
        while True:
            v = self.vehicle
            ekf_ok = v.ekf_flags is None or (v.ekf_flags & EKF_POSITION_FLAGS) != 0
            if ekf_ok:
                last = self.commands.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
                if last == mavlink.MAV_RESULT_ACCEPTED:
                    return
            if time.monotonic() > deadline:
                why = "EKF has no position yet" if not ekf_ok else result_name(last)
                hint = f" (vehicle says: {v.texts[-1]})" if v.texts else ""
                raise RunError(f"vehicle did not arm within {self.options.arm_timeout_s:g} s: {why}{hint}")
            end = time.monotonic() + 1.0
            while time.monotonic() < end:
                self.poll(0.05)
                self.tick()

    def _version_components(self) -> list[int]:
        """Who is asked for AUTOPILOT_VERSION: the vehicle, and the perception component (it owns the map)."""
        return [self.vehicle.component_id, protocol.PERCEPTION_COMPONENT_ID]

    def _request_autopilot_version(self) -> None:
        """MAV_CMD_REQUEST_MESSAGE AUTOPILOT_VERSION to the vehicle and to a perception component, if one is
        there (their acks and replies come through ``poll``)."""
        for component in self._version_components():
            self.commands.send(component, _REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)

    def _version_pending(self) -> bool:
        """True while an AUTOPILOT_VERSION that matters may still come: the vehicle's, and the perception's once
        the perception is known to be there (it answered a parameter)."""
        v = self.vehicle
        wanted = [v.component_id]
        if v.params_from_perception:
            wanted.append(protocol.PERCEPTION_COMPONENT_ID)
        for component in wanted:
            ack = self.commands.result(component, _REQUEST_MESSAGE)
            if component not in v.versions_seen and (ack is None or ack == mavlink.MAV_RESULT_ACCEPTED):
                return True
        return False


def _check_fits(meta: ModelMetadata, source: str, vehicle: VehicleState) -> None:
    """Refuse a model trained for another map than the one the vehicle names (qnav sim's uid2 tag), or for
    another scale or sensor reach than the vehicle's parameters say; a parameter outside its bound is refused."""
    if vehicle.map_hash is not None:
        meta.check_fits(map_hash=vehicle.map_hash, source=source, map_name=_builtin_map_name(vehicle.map_hash))
    params = vehicle.params
    for name, bound in _PARAM_BOUNDS:  # the same ranges the sim's world has (core/bounds.py)
        if name in params:
            CORE.check(bound, params[name], f"the vehicle's {name}", RunError)
    scale = params.get("SIM_SCALE")
    if scale is not None and abs(scale - meta.px_to_m) > 1e-6 * meta.px_to_m:  # a float32 parameter
        meta.check_fits(px_to_m=scale, source=source)
    if "SIM_D_MAX" in params and abs(params["SIM_D_MAX"] - meta.d_max) > 1e-3:
        raise ModelMetadataError(
            f"{source}: model was trained with range sensors of {meta.d_max:g} px, "
            f"the vehicle's reach {params['SIM_D_MAX']:g} px"
        )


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
