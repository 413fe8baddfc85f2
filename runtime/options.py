"""Options, constants and errors of the companion loop (:mod:`qnav.runtime.companion`)."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

from qnav.core.bounds import CORE
from qnav.core.errors import QnavError
from qnav.link.dialect import mavlink
from qnav.runtime.bounds import RUNTIME
from qnav.runtime.loop_guard import DEFAULT_BALL_MARGIN, DEFAULT_MARGIN

RUN_SUMMARY_FORMAT = "qnav-run-summary/1"
#: Message ids the loop decodes; everything else is skipped undecoded (after its CRC check).
WANTED = frozenset(
    getattr(mavlink, f"MAVLINK_MSG_ID_{name}")
    for name in (
        "HEARTBEAT",
        "LOCAL_POSITION_NED",
        "DISTANCE_SENSOR",
        "OBSTACLE_DISTANCE_3D",
        "DEBUG_VECT",
        "STATUSTEXT",
        "COMMAND_ACK",
        "PARAM_VALUE",
        "SET_POSITION_TARGET_LOCAL_NED",
        "EKF_STATUS_REPORT",
        "AUTOPILOT_VERSION",
        "ATTITUDE",  # the vehicle's heading and yaw rate (a rover's motion: docs/vehicle.md)
    )
)
#: PX4 custom modes (main mode in bits 16..23, sub mode in bits 24..31).
PX4_MAIN_OFFBOARD = 6
PX4_MAIN_AUTO, PX4_SUB_LOITER = 4, 3
#: qnav sim parameters the runtime reads (a real autopilot does not have them).
SIM_PARAMS = ("SIM_SCALE", "SIM_D_MAX", "SIM_GOAL_RADIUS", "SIM_LOCKSTEP")
#: Streams asked of an autopilot that is not qnav sim: (message id, interval µs).
STREAM_REQUESTS = (
    (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 100_000),
    (mavlink.MAVLINK_MSG_ID_ATTITUDE, 100_000),
    (mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT, 1_000_000),
)
#: ArduPilot EKF_STATUS_REPORT flags that GUIDED position control needs.
EKF_POSITION_FLAGS = mavlink.EKF_POS_HORIZ_REL | mavlink.EKF_POS_HORIZ_ABS


#: Outcomes that end a run normally: the vehicle is left holding (HOLD / AUTO.LOITER) always.
NORMAL_ENDS = frozenset({"goal", "max_steps", "interrupted"})
#: Outcomes where the vehicle is no longer ours to command: a pilot took over, or it disarmed.
HANDED_BACK_ENDS = frozenset({"takeover", "disarmed"})
#: ``--abnormal-end`` choices (:attr:`RunOptions.abnormal_end`).
ABNORMAL_END_CHOICES = ("hold", "leave")
#: The warm-up's lead before the next telemetry is due (ms): the telemetry's arrival jitters by ±0.7 ms at 10
#: Hz on a virtual machine, so the warm-up comes early enough to be before it, and the spin's re-warms keep the
#: caches warm until it comes (docs/runtime.md, "Benchmarks").
DEFAULT_WARM_LEAD_MS = 1.5
#: After the warm-up, poll without sleeping for up to this long (ms) until the telemetry comes: a sleeping
#: virtual CPU's core serves others and comes back with cold caches (docs/runtime.md, "Benchmarks"). At 10 Hz
#: it costs about 1.5 % of a core (the warm-up's lead is the usual wait; at most 3 %).
DEFAULT_SPIN_MS = 3.0
#: While it spins, the student network runs again (without effect) once this long (ms) has passed since it last
#: ran: on a host whose other tenants share the core's caches, a network's weights leave them within a few
#: hundred µs (docs/runtime.md, "Benchmarks"). One run is ≈ 15 µs hot, the longest a datagram then waits.
REWARM_MS = 0.1


class RunError(QnavError):
    """The run could not start (no vehicle, refused commands, no goal, ...)."""


@dataclass
class RunOptions:
    """Options of :class:`Companion` (the ``qnav run`` flags)."""

    goal_px: tuple[float, float] | None = None
    budget_ms: float = 10.0
    max_steps: int | None = None
    telemetry_timeout_s: float = 0.5
    heartbeat_timeout_s: float = 3.0
    connect_timeout_s: float = 10.0
    command_timeout_s: float = 1.0
    arm_timeout_s: float = 30.0
    param_timeout_s: float = 0.5
    resend_hz: float = 20.0
    #: None: ask the vehicle (qnav sim's SIM_LOCKSTEP); True: one setpoint per step, no re-sends.
    lockstep: bool | None = None
    loop_guard: bool = True
    #: The guard's margins once the world has shown it is uncertain (runtime/loop_guard.py): px beyond a move's
    #: length the range sensor along it must read, and px of clearance a move's end keeps from a ball's edge.
    #: A vehicle that lags its setpoints (a car turning on a radius) needs more than the point robot's.
    guard_margin_px: float = DEFAULT_MARGIN
    ball_margin_px: float = DEFAULT_BALL_MARGIN
    #: The vehicle guard (runtime/vehicle_guard.py): the rover parameter set (name or JSON file) whose predicted
    #: path checks every carrot; None: off (the point robot's carrots as the network picks them).
    vehicle_guard: str | None = None
    #: The guarded rover's cruise speed (m/s; None: the set's), the autopilot's WP_SPEED / RO_SPEED_LIM.
    vehicle_speed_ms: float | None = None
    #: LOCAL_NED (north, east) in metres of the map's bottom-left corner.
    map_origin_ned: tuple[float, float] = (0.0, 0.0)
    #: Arena (width, height) in px; None: the model's (metadata architecture), else 600 × 600.
    arena_px: tuple[float, float] | None = None
    #: Obstacle tracks older than this (vehicle ms) are dropped.
    obstacle_max_age_ms: int = 500
    #: Map content hash the vehicle's map must have (from ``--map``), checked before connecting.
    map_hash: str | None = None
    #: The ``--map`` given (a built-in name or a file): the vehicle guard's obstacles; None: the model's map.
    map_spec: str | None = None
    #: The world's sensors (range readings) older than this many wall seconds while the vehicle still reports
    #: positions: the perception is lost and the run ends ("world_lost").
    world_timeout_s: float = 3.0
    #: What an abnormal end (collision, world or link lost, timeout, runtime error) leaves the vehicle in:
    #: "hold" commands HOLD (PX4: AUTO.LOITER) before stopping; "leave" only stops sending setpoints.
    abnormal_end: str = "hold"
    #: Waypoint mode (px; 0: off, a step on every new position). With R > 0 the next step is planned only
    #: when the vehicle is within R px of the last target or as far along its move, or ``waypoint_timeout_s``
    #: after it was sent: the
    #: planner then decides where its training decided — one move B apart — and a vehicle that turns on a
    #: radius follows the moves instead of chasing a carrot that changes ten times a second. Not in lockstep.
    waypoint_radius_px: float = 0.0
    waypoint_timeout_s: float = 5.0
    #: Run the step once without effect this many ms before the next telemetry is due (its period measured
    #: from the arrivals), so that the step meets warm caches; 0: never. Not in lockstep.
    warm_lead_ms: float = DEFAULT_WARM_LEAD_MS
    #: After the warm-up, poll without sleeping for up to this many ms until the telemetry comes (0: sleep).
    spin_ms: float = DEFAULT_SPIN_MS
    #: Called after every step with a :class:`Progress`.
    progress: Callable[[Progress], None] | None = None
    #: Called once with a one-line notice when the vehicle tracks more obstacles than the model was
    #: trained with (the run goes on: the nearest six fill the state's slots).
    notice: Callable[[str], None] | None = None
    #: The clock (seconds) the rate limit of the run's STATUSTEXT notices runs on (:mod:`qnav.link.notices`).
    notice_clock: Callable[[], float] = time.monotonic

    def validate(self) -> RunOptions:
        """Every number inside its declared range (runtime/bounds.py, core/bounds.py): a one-line error naming
        the ``qnav run`` option, before anything is connected, armed or sent."""
        for field_name, option in _OPTION_OF_FIELD.items():
            RUNTIME.check(field_name, getattr(self, field_name), option)
        if self.abnormal_end not in ABNORMAL_END_CHOICES:
            choices = ", ".join(ABNORMAL_END_CHOICES)
            raise QnavError(f"--abnormal-end must be one of {choices}, got {self.abnormal_end!r}")
        if self.max_steps is not None:
            if not isinstance(self.max_steps, int):
                raise QnavError(f"--max-steps must be a positive integer, got {self.max_steps!r}")
            RUNTIME.check("max_steps", self.max_steps, "--max-steps")
        if self.goal_px is not None:
            for v in self.goal_px:
                CORE.check("position_px", v, "--goal")
        for v in self.map_origin_ned:
            CORE.check("map_origin_ned_m", v, "--map-origin-ned")
        if self.vehicle_speed_ms is not None:
            CORE.check("cruise_speed_ms", self.vehicle_speed_ms, "--vehicle-speed")
        return self


#: The ``qnav run`` option of each bounded :class:`RunOptions` field (the field's name is its bound's).
_OPTION_OF_FIELD = {
    "budget_ms": "--budget-ms",
    "telemetry_timeout_s": "--telemetry-timeout",
    "heartbeat_timeout_s": "--heartbeat-timeout",
    "connect_timeout_s": "--connect-timeout",
    "arm_timeout_s": "--arm-timeout",
    "resend_hz": "--resend-hz",
    "world_timeout_s": "--world-timeout",
    "guard_margin_px": "--guard-margin",
    "ball_margin_px": "--ball-margin",
    "warm_lead_ms": "--warm-lead",
    "spin_ms": "--spin",
    "waypoint_radius_px": "--waypoint-radius",
    "waypoint_timeout_s": "--waypoint-timeout",
}


@dataclass
class Progress:
    """What :attr:`RunOptions.progress` receives after each step."""

    step: int
    time_boot_ms: int
    position_px: tuple[float, float]
    goal_px: tuple[float, float]
    distance_px: float
    action: int  # −1: a hold setpoint
    latency_us: float  # telemetry in → setpoint out
    decoded_latency_us: float = 0.0  # position decoded → setpoint out
    inference_us: float = 0.0  # the step's inference (both networks where a fallback ran); 0 for a stale hold
