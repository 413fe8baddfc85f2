"""The companion loop of ``qnav run``: telemetry in, the DQN planner under a latency budget, setpoints out.

Sequence (DESIGN.md §4–5, docs/runtime.md):

1. **connect** — heartbeat as a companion computer (compid 191, MAV_TYPE_ONBOARD_CONTROLLER) and wait
   for the vehicle's HEARTBEAT (the first one whose autopilot is not MAV_AUTOPILOT_INVALID);
2. **check** — ask the vehicle's system for qnav sim's parameters (SIM_SCALE, SIM_D_MAX,
   SIM_GOAL_RADIUS, SIM_LOCKSTEP; a real autopilot simply does not answer) and the vehicle for
   AUTOPILOT_VERSION (MAV_CMD_REQUEST_MESSAGE; qnav sim names its map in uid2,
   :func:`qnav.link.protocol.decode_map_uid2`), and refuse a model whose metadata does not fit; nothing
   is armed, switched or set before this passed;
3. **ready** — wait for a position, the 8 range sensors and a goal (``--goal`` or the vehicle's
   DEBUG_VECT "GOAL"); warm the ONNX session up;
4. **engage** — ArduPilot: GUIDED, then arm (retried while the autopilot says it is not ready, e.g.
   EKF still converging); PX4: stream hold setpoints for a second, OFFBOARD, arm;
5. **loop** — per LOCAL_POSITION_NED (sent last in a step, so the step's sensor set is complete): the
   state (:func:`qnav.core.state.fill_state`), Q-values (:class:`~qnav.runtime.policy.SingleStateRunner`),
   the loop-guarded action (:meth:`~qnav.runtime.loop_guard.LoopGuard.choose_one`, the planner
   ``qnav eval`` measures), setpoint ``q + B·a`` → LOCAL_NED → SET_POSITION_TARGET_LOCAL_NED
   (:class:`~qnav.link.packers.SetpointPacker`); the setpoint is re-sent at ``resend_hz`` between steps
   (not in the sim's lockstep mode, where every setpoint is a step);
6. **stop** — at the goal (HOLD), at ``max_steps`` (HOLD), or when the vehicle ends it: left GUIDED
   (pilot takeover: no more setpoints), disarmed, heartbeat lost, or the sim reported a collision or
   timeout. A summary (steps, outcome, latency percentiles, misses, failsafes) is returned and written.

Failsafes: telemetry older than ``telemetry_timeout_s`` → a hold setpoint (the last confirmed position)
and a STATUSTEXT, repeated until fresh telemetry arrives; a failed or non-finite inference, or a step
that is over budget when its action is chosen → a hold setpoint, counted; sensor values that are not
finite or out of range are sanitised and counted; a setpoint is never non-finite.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import ardupilotmega as mavlink
from qnav.core import state as S
from qnav.core.errors import QnavError
from qnav.core.frames import MapFrame
from qnav.core.model_metadata import ModelMetadataError
from qnav.link import protocol
from qnav.link.protocol import EventKind, RoverMode
from qnav.runtime.loop_guard import LoopGuard
from qnav.runtime.policy import OnnxPolicy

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
    (mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT, 1_000_000),
)
#: ArduPilot EKF_STATUS_REPORT flags that GUIDED position control needs.
EKF_POSITION_FLAGS = mavlink.EKF_POS_HORIZ_REL | mavlink.EKF_POS_HORIZ_ABS
#: Outcomes (summary ``outcome``) and whether they are a success.
OUTCOMES = ("goal", "collision", "timeout", "takeover", "disarmed", "link_lost", "max_steps", "interrupted")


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
    #: LOCAL_NED (north, east) in metres of the map's bottom-left corner.
    map_origin_ned: tuple[float, float] = (0.0, 0.0)
    #: Arena (width, height) in px; None: the model's (metadata architecture), else 600 × 600.
    arena_px: tuple[float, float] | None = None
    #: Obstacle tracks older than this (vehicle ms) are dropped.
    obstacle_max_age_ms: int = 500
    #: Map content hash the vehicle's map must have (from ``--map``), checked before connecting.
    map_hash: str | None = None
    #: Called after every step with a :class:`Progress`.
    progress: Callable[[Progress], None] | None = None
    #: Called once with a one-line notice when the vehicle tracks more obstacles than the model was
    #: trained with (the run goes on: the nearest six fill the state's slots).
    notice: Callable[[str], None] | None = None

    def validate(self) -> RunOptions:
        def positive(name: str, value: float, allow_zero: bool = False) -> None:
            ok = isinstance(value, int | float) and math.isfinite(value) and (value >= 0 if allow_zero else value > 0)
            if not ok:
                raise QnavError(
                    f"{name} must be a {'non-negative' if allow_zero else 'positive'} number, got {value!r}"
                )

        positive("--budget-ms", self.budget_ms)
        positive("--telemetry-timeout", self.telemetry_timeout_s)
        positive("--heartbeat-timeout", self.heartbeat_timeout_s)
        positive("--connect-timeout", self.connect_timeout_s)
        positive("--arm-timeout", self.arm_timeout_s)
        positive("--resend-hz", self.resend_hz, allow_zero=True)
        if self.max_steps is not None and (not isinstance(self.max_steps, int) or self.max_steps < 1):
            raise QnavError(f"--max-steps must be a positive integer, got {self.max_steps!r}")
        if self.goal_px is not None and not all(math.isfinite(v) for v in self.goal_px):
            raise QnavError(f"--goal must be two finite numbers X,Y in map px, got {self.goal_px!r}")
        return self


@dataclass
class Progress:
    """What :attr:`RunOptions.progress` receives after each step."""

    step: int
    time_boot_ms: int
    position_px: tuple[float, float]
    goal_px: tuple[float, float]
    distance_px: float
    action: int  # −1: a hold setpoint
    latency_us: float


# ------------------------------------------------------------------------------------------ frames
@dataclass(frozen=True)
class ScalarFrame:
    """A :class:`~qnav.core.frames.MapFrame` as two scalar affine maps for the per-step path.

    The coefficients are read off the MapFrame itself (its origin and the images of the unit vectors),
    so this is the same transform, evaluated with Python floats instead of small numpy arrays.
    """

    px_origin: tuple[float, float]  # px of NED (0, 0)
    px_per_north: tuple[float, float]
    px_per_east: tuple[float, float]
    ned_origin: tuple[float, float]  # NED of px (0, 0)
    ned_per_x: tuple[float, float]
    ned_per_y: tuple[float, float]
    down_m: float

    @classmethod
    def of(cls, frame: MapFrame) -> ScalarFrame:
        def pair(a: np.ndarray) -> tuple[float, float]:
            return float(a[0]), float(a[1])

        return cls(
            pair(frame.to_px(np.zeros(2))),
            pair(frame.delta_to_px(np.array([1.0, 0.0]))),
            pair(frame.delta_to_px(np.array([0.0, 1.0]))),
            pair(frame.to_ned(np.zeros(2))),
            pair(frame.delta_to_ned(np.array([1.0, 0.0]))),
            pair(frame.delta_to_ned(np.array([0.0, 1.0]))),
            float(frame.down_m),
        )

    def to_px(self, north: float, east: float) -> tuple[float, float]:
        o, a, b = self.px_origin, self.px_per_north, self.px_per_east
        return o[0] + north * a[0] + east * b[0], o[1] + north * a[1] + east * b[1]

    def to_ned(self, x: float, y: float) -> tuple[float, float]:
        o, a, b = self.ned_origin, self.ned_per_x, self.ned_per_y
        return o[0] + x * a[0] + y * b[0], o[1] + x * a[1] + y * b[1]


def _finite(v: float) -> bool:
    return v - v == 0.0


# --------------------------------------------------------------------------------------- telemetry
class Telemetry:
    """The newest sensor values of the vehicle in map px, sanitised (every fix is counted)."""

    def __init__(self, frame: MapFrame, d_max_px: float, arena_px: tuple[float, float], obstacle_max_age_ms: int):
        self.frame = frame
        self.fast = ScalarFrame.of(frame)
        self.d_max = float(d_max_px)
        self.cm_to_px = float(protocol.cm_to_px(1.0, frame))
        self.width, self.height = float(arena_px[0]), float(arena_px[1])
        self.obstacle_max_age_ms = int(obstacle_max_age_ms)
        self.sensor_of_orientation = {int(o): i for i, o in enumerate(protocol.SENSOR_ORIENTATIONS)}
        self.x = self.y = math.nan
        self.down = float(frame.down_m)
        self.time_ms = -1
        self.position_rx_ns = 0
        self.position_wall = -math.inf
        self.ranges = [self.d_max] * S.N_RANGES
        self.range_time_ms = [-1] * S.N_RANGES
        self.tracks: dict[int, list] = {}
        self.goal: tuple[float, float] | None = None
        self.goal_radius: float | None = None
        self._last_vect_goal: tuple[float, float] | None = None
        self.sanitised: dict[str, int] = {}

    def _count(self, what: str) -> None:
        self.sanitised[what] = self.sanitised.get(what, 0) + 1

    @property
    def have_position(self) -> bool:
        return self.time_ms >= 0

    @property
    def have_ranges(self) -> bool:
        return min(self.range_time_ms) >= 0

    def on_position(self, msg, rx_ns: int) -> bool:
        """LOCAL_POSITION_NED; True when it is a new, usable sample (a step may follow)."""
        north, east, down = msg.x, msg.y, msg.z
        if not (_finite(north) and _finite(east)):
            self._count("position_non_finite")
            return False
        t = int(msg.time_boot_ms)
        if t < self.time_ms:
            self._count("position_out_of_order")
            return False
        x, y = self.fast.to_px(north, east)
        if not (0.0 <= x <= self.width and 0.0 <= y <= self.height):
            self._count("position_outside_arena")
            x = min(max(x, 0.0), self.width)
            y = min(max(y, 0.0), self.height)
        self.x, self.y = x, y
        if _finite(down):
            self.down = down
        new = t > self.time_ms
        self.time_ms = t
        self.position_rx_ns = rx_ns
        self.position_wall = time.monotonic()
        return new

    def on_distance(self, msg) -> None:
        i = self.sensor_of_orientation.get(int(msg.orientation))
        if i is None:
            self._count("range_unknown_orientation")
            return
        cm = int(msg.current_distance)
        if msg.max_distance and cm > msg.max_distance:
            reading = self.d_max  # no return within range
        else:
            reading = cm * self.cm_to_px
            if reading > self.d_max:
                reading = self.d_max
        self.ranges[i] = reading
        self.range_time_ms[i] = int(msg.time_boot_ms)

    def on_obstacle(self, msg) -> None:
        if msg.frame != mavlink.MAV_FRAME_LOCAL_NED:
            self._count("obstacle_frame")
            return
        if not (_finite(msg.x) and _finite(msg.y)):
            self._count("obstacle_non_finite")
            return
        x, y = self.fast.to_px(msg.x, msg.y)
        lo_x, hi_x, lo_y, hi_y = -self.width, 2 * self.width, -self.height, 2 * self.height
        if not (lo_x <= x <= hi_x and lo_y <= y <= hi_y):
            self._count("obstacle_out_of_range")
            x, y = min(max(x, lo_x), hi_x), min(max(y, lo_y), hi_y)
        track = self.tracks.get(int(msg.obstacle_id))
        if track is None:
            self.tracks[int(msg.obstacle_id)] = [x, y, int(msg.time_boot_ms)]
        else:
            track[0], track[1], track[2] = x, y, int(msg.time_boot_ms)

    def on_goal_vect(self, msg) -> bool:
        """DEBUG_VECT "GOAL" (qnav sim); True when it moved the goal (a repeated value does not)."""
        decoded = protocol.decode_goal(msg, self.frame)
        if decoded is None:
            return False
        (gx, gy), radius = decoded
        if not (_finite(gx) and _finite(gy)):
            self._count("goal_non_finite")
            return False
        goal = (float(gx), float(gy))
        if _finite(radius) and radius > 0:
            self.goal_radius = radius
        if goal == self._last_vect_goal:
            return False
        self._last_vect_goal = goal
        return True

    @property
    def vehicle_goal(self) -> tuple[float, float] | None:
        return self._last_vect_goal

    def obstacles(self) -> list[tuple[float, float]]:
        """Tracks no older than the age limit at the current position time, in id order of arrival."""
        oldest = self.time_ms - self.obstacle_max_age_ms
        return [(t[0], t[1]) for t in self.tracks.values() if t[2] >= oldest]

    def sensors_fresh(self, max_age_ms: float) -> bool:
        return min(self.range_time_ms) >= self.time_ms - max_age_ms


# ------------------------------------------------------------------------------------------ timing
class LatencyRecorder:
    """Per-step times in ns, kept in preallocated arrays (doubled when full)."""

    def __init__(self, capacity: int = 1 << 14):
        self.step = np.zeros(capacity, dtype=np.int64)
        self.decode = np.zeros(capacity, dtype=np.int64)
        self.inference = np.zeros(capacity, dtype=np.int64)
        self.n = 0

    def record(self, step_ns: int, decode_ns: int, inference_ns: int) -> None:
        if self.n == len(self.step):
            for name in ("step", "decode", "inference"):
                a = getattr(self, name)
                setattr(self, name, np.concatenate([a, np.zeros_like(a)]))
        i = self.n
        self.step[i] = step_ns
        self.decode[i] = decode_ns
        self.inference[i] = inference_ns
        self.n = i + 1

    @staticmethod
    def percentiles(ns: np.ndarray) -> dict[str, float | None]:
        if len(ns) == 0:
            return {"p50": None, "p99": None, "p99.9": None, "max": None, "mean": None}
        us = ns / 1000.0
        p50, p99, p999 = np.percentile(us, [50, 99, 99.9])
        return {
            "p50": round(float(p50), 2),
            "p99": round(float(p99), 2),
            "p99.9": round(float(p999), 2),
            "max": round(float(us.max()), 2),
            "mean": round(float(us.mean()), 2),
        }

    def summary(self) -> dict:
        n = self.n
        return {
            "telemetry_in_to_setpoint_out": self.percentiles(self.step[:n]),
            "position_decoded_to_setpoint_out": self.percentiles(self.decode[:n]),
            "inference": self.percentiles(self.inference[:n]),
        }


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
    #: AUTOPILOT_VERSION received from the vehicle component.
    version_seen: bool = False
    #: Map content hash prefix (16 hex digits) from AUTOPILOT_VERSION.uid2 (qnav sim); None: not told.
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


# ------------------------------------------------------------------------------------- the hot path
class StepPlanner:
    """The per-step hot path: telemetry values → state → Q-values → action → setpoint frame.

    ``runner`` is anything with a ``state`` (24,) float32 buffer, a ``q`` (8,) output and ``run()``
    (:class:`~qnav.runtime.policy.SingleStateRunner` in the runtime; the benchmarks plug torch and numpy
    runners into the same step). No numpy array is allocated per step.
    """

    def __init__(
        self,
        runner,
        guard: LoopGuard | None,
        moves: list[list[float]],
        frame: ScalarFrame,
        packer,
        budget_ns: int,
    ):
        self.runner, self.guard, self.moves, self.frame, self.packer = runner, guard, moves, frame, packer
        self.budget_ns = budget_ns
        self.inference_ns = 0
        self.hold_reason = ""
        self.last_ned = (0.0, 0.0)

    def plan(
        self,
        x: float,
        y: float,
        ranges: list[float],
        obstacles: list[tuple[float, float]],
        goal_x: float,
        goal_y: float,
        rx_ns: int,
    ) -> tuple[float, float, int]:
        """Target (x, y) px and the action (−1: hold at (x, y), see :attr:`hold_reason`)."""
        runner = self.runner
        S.fill_state(runner.state, x, y, ranges, obstacles, goal_x, goal_y)
        t0 = time.perf_counter_ns()
        try:
            runner.run()
            q = runner.q.tolist()
            total = sum(q)  # NaN or ±inf if any value is (8 float32 values cannot overflow a float64)
            ok = total - total == 0.0
        except Exception:  # any failure of the session is a hold, not a crash
            ok = False
        t1 = time.perf_counter_ns()
        self.inference_ns = t1 - t0
        if not ok:
            self.hold_reason = "inference"
            return x, y, -1
        if t1 - rx_ns > self.budget_ns:
            self.hold_reason = "budget"
            return x, y, -1
        if self.guard is not None:
            state = runner.state
            sx, sy = state.item(0), state.item(1)  # the position as the state holds it (float32), as in eval
            action = self.guard.choose_one(q, sx, sy)
        else:
            action = max(range(len(q)), key=q.__getitem__)
        mx, my = self.moves[action]
        return x + mx, y + my, action

    def setpoint(self, time_ms: int, x: float, y: float, down: float) -> bytes | None:
        """The SET_POSITION_TARGET_LOCAL_NED frame of target (x, y) px; None if it would not be finite."""
        north, east = self.frame.to_ned(x, y)
        if not (north - north == 0.0 and east - east == 0.0):
            return None
        self.last_ned = (north, east)
        return self.packer.pack(time_ms, north, east, down)


# ---------------------------------------------------------------------------------------- companion
class Companion:
    """One run of the planner against one vehicle (see the module docstring)."""

    def __init__(
        self,
        policy: OnnxPolicy,
        link,
        options: RunOptions | None = None,
    ):
        self.policy = policy
        self.meta = policy.metadata
        self.link = link
        self.options = options = (options or RunOptions()).validate()
        arch = self.meta.architecture or {}
        arena = options.arena_px or (float(arch.get("width", 600.0)), float(arch.get("height", 600.0)))
        self.frame = MapFrame.for_map(arena[1], scale=self.meta.px_to_m, offset_ne=tuple(options.map_origin_ned))
        self.telemetry = Telemetry(self.frame, self.meta.d_max, arena, options.obstacle_max_age_ms)
        self.runner = policy.single_state_runner()
        self.guard = (
            LoopGuard(1, np.asarray(self.meta.actions, dtype=np.float64), self.meta.b_px)
            if options.loop_guard
            else None
        )
        self.moves = (self.meta.b_px * np.asarray(self.meta.actions, dtype=np.float64)).tolist()
        self.budget_ns = int(options.budget_ms * 1e6)
        self.vehicle = VehicleState()
        self.lockstep = bool(options.lockstep) if options.lockstep is not None else False
        self.vehicle_params: dict[str, float] = {}
        self.goal: tuple[float, float] | None = options.goal_px
        self.goal_source = "--goal" if options.goal_px is not None else None
        self.goal_radius = float(self.meta.goal_radius)
        self.goals: list[list] = []
        self.latency = LatencyRecorder()
        self.path: list[list] = []
        self.steps = 0
        self.holds = {"budget": 0, "inference": 0, "stale": 0}
        self.late = 0
        #: The most obstacle tracks any step's state was built from.
        self.max_tracked = 0
        self.stale_events: list[dict] = []
        self.engaged = False
        self.outcome: str | None = None
        self.outcome_detail = ""
        self._packer = None
        self.planner: StepPlanner | None = None
        self._last_setpoint: tuple[int, float, float, float] | None = None
        self._last_send = -math.inf
        self._last_heartbeat_out = -math.inf
        self._stepped_ms = -1
        self._holding_stale = False
        self._goal_event = False
        self._end_events: list[tuple[str, str]] = []
        self._left_mode = False
        self._disarmed = False
        self._pending_acks: dict[int, int] = {}
        self.started_wall = time.time()

    # ---------------------------------------------------------------------------------- run
    def run(self) -> dict:
        """Connect, check, engage, drive until an outcome; returns the summary (also written to the log)."""
        try:
            self._connect()
            self._query_vehicle()
            self._wait_ready()
            self._warm_up()
            self._engage()
            self._loop()
        except KeyboardInterrupt:
            self._end("interrupted")
        finally:
            if self.engaged and self.outcome in ("goal", "max_steps", "interrupted"):
                self._command_hold()
        return self.summary()

    # ------------------------------------------------------------------------------ messages
    def _poll(self, timeout: float) -> None:
        """Receive for up to ``timeout`` s and handle everything (stepping on a new position)."""
        batch = self.link.poll(timeout)
        if not batch:
            return
        if not self.vehicle.known:  # a greeting may carry the sensors before the vehicle's HEARTBEAT
            for inc in batch:
                if inc.msg.get_msgId() == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
                    self._on_heartbeat(inc.msg)
        last_lpn = -1
        for k, inc in enumerate(batch):
            if inc.msg.get_msgId() == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
                last_lpn = k
        fresh = False
        for k, inc in enumerate(batch):
            try:
                fresh |= self._handle(inc.msg, inc.t_ns)
            except Exception:  # a message no handler foresaw must never end the run
                self.telemetry._count("message_handler_error")
            if k == last_lpn and fresh and self.engaged and self.outcome is None:
                decoded_ns = time.perf_counter_ns()
                self._check_end()
                if self.outcome is None:
                    self._step(self.telemetry.position_rx_ns, decoded_ns)
                fresh = False
        if self.engaged and self.outcome is None:
            self._check_end()

    def _handle(self, msg, rx_ns: int) -> bool:
        """Handle one message; True for a new position of the vehicle."""
        mid = msg.get_msgId()
        src_sys = msg.get_srcSystem()
        v = self.vehicle
        if mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            self._on_heartbeat(msg)
            return False
        if not v.known or src_sys != v.system_id:
            if mid == mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED:
                self._on_goal_message(msg)
            return False
        if mid == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            return self.telemetry.on_position(msg, rx_ns) and msg.time_boot_ms > self._stepped_ms
        if mid == mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR:
            self.telemetry.on_distance(msg)
        elif mid == mavlink.MAVLINK_MSG_ID_OBSTACLE_DISTANCE_3D:
            self.telemetry.on_obstacle(msg)
        elif mid == mavlink.MAVLINK_MSG_ID_DEBUG_VECT:
            if self.telemetry.on_goal_vect(msg) and self.options.goal_px is None:
                self._set_goal(self.telemetry.vehicle_goal, "vehicle")
            elif self.telemetry.goal_radius is not None:
                self.goal_radius = self.telemetry.goal_radius
        elif mid == mavlink.MAVLINK_MSG_ID_STATUSTEXT:
            self._on_statustext(msg)
        elif mid == mavlink.MAVLINK_MSG_ID_COMMAND_ACK:
            if protocol.targets_us(msg, self.link.system_id, self.link.component_id):
                self._pending_acks[int(msg.command)] = int(msg.result)
        elif mid == mavlink.MAVLINK_MSG_ID_PARAM_VALUE:
            name = (
                msg.param_id.rstrip("\x00")
                if isinstance(msg.param_id, str)
                else msg.param_id.decode(errors="replace").rstrip("\x00")
            )
            if _finite(msg.param_value):
                self.vehicle_params[name] = float(msg.param_value)
        elif mid == mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED:
            self._on_goal_message(msg)
        elif mid == mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT:
            v.ekf_flags = int(msg.flags)
        elif mid == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION and msg.get_srcComponent() == v.component_id:
            v.version_seen = True
            v.map_hash = protocol.decode_map_uid2(msg.uid2)
        return False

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

    def _on_goal_message(self, msg) -> None:
        """A goal from a GCS: SET_POSITION_TARGET_LOCAL_NED addressed to this companion (docs/runtime.md)."""
        if msg.target_component != self.link.component_id or msg.target_system not in (
            0,
            self.link.system_id,
        ):
            return
        if msg.coordinate_frame != mavlink.MAV_FRAME_LOCAL_NED or not (_finite(msg.x) and _finite(msg.y)):
            self.telemetry._count("goal_message_invalid")
            return
        x, y = self.telemetry.fast.to_px(float(msg.x), float(msg.y))
        if not (0 <= x <= self.telemetry.width and 0 <= y <= self.telemetry.height):
            self.telemetry._count("goal_message_outside_arena")
            self._statustext(mavlink.MAV_SEVERITY_WARNING, "qnav: goal outside the map, ignored")
            return
        self._set_goal((x, y), "gcs")
        self._statustext(mavlink.MAV_SEVERITY_NOTICE, f"qnav: new goal N {msg.x:.1f} E {msg.y:.1f}")

    def _set_goal(self, goal: tuple[float, float] | None, source: str) -> None:
        if goal is None or goal == self.goal:
            return
        self.goal = (float(goal[0]), float(goal[1]))
        self.goal_source = source
        self._goal_event = False
        self.goals.append([self.steps, round(self.goal[0], 4), round(self.goal[1], 4), source])

    # -------------------------------------------------------------------------------- sending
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

    def _command(self, command: int, *params: float, timeout: float | None = None) -> int | None:
        """COMMAND_LONG to the vehicle; its COMMAND_ACK result (None: no answer in time, after 3 tries)."""
        v = self.vehicle
        wait = self.options.command_timeout_s if timeout is None else timeout
        p = [*params, *([0.0] * (7 - len(params)))]
        for attempt in range(3):
            self._pending_acks.pop(command, None)
            self.link.send_one(self.link.encoder.command_long_encode(v.system_id, v.component_id, command, attempt, *p))
            deadline = time.monotonic() + wait
            while time.monotonic() < deadline:
                self._poll(min(0.05, deadline - time.monotonic()))
                self._timers()
                if command in self._pending_acks:
                    return self._pending_acks.pop(command)
        return None

    def _set_mode(self, custom_mode: int, sub_mode: int = 0) -> int | None:
        return self._command(
            mavlink.MAV_CMD_DO_SET_MODE,
            float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
            float(custom_mode),
            float(sub_mode),
        )

    def _command_hold(self) -> None:
        """Leave the vehicle holding position (HOLD on ArduPilot, AUTO.LOITER on PX4)."""
        if self.outcome in ("link_lost",) or not self.vehicle.known:
            return
        try:
            if self.vehicle.is_px4:
                self._set_mode(PX4_MAIN_AUTO, PX4_SUB_LOITER)
            else:
                self._set_mode(RoverMode.HOLD)
        except KeyboardInterrupt:
            pass

    def _send_setpoint(self, time_ms: int, x: float, y: float) -> bytes | None:
        """Pack and send a setpoint at map px (x, y) (not logged: callers log); never a non-finite one."""
        down = self.telemetry.down
        frame = self.planner.setpoint(time_ms, x, y, down)
        if frame is None:
            return None
        self.link.write(frame)
        self._last_setpoint = (time_ms, *self.planner.last_ned, down)
        self._last_send = time.monotonic()
        return frame

    def _timers(self) -> None:
        now = time.monotonic()
        if now - self._last_heartbeat_out >= 1.0:
            self._heartbeat()
        if not self.engaged or self.outcome is not None:
            return
        opts = self.options
        tel = self.telemetry
        age = now - tel.position_wall
        if age > opts.telemetry_timeout_s and not self._holding_stale:
            self._holding_stale = True
            self.holds["stale"] += 1
            self.stale_events.append(
                {"step": self.steps, "age_s": round(age, 4), "hold_px": [round(tel.x, 4), round(tel.y, 4)]}
            )
            frame = self._send_setpoint(tel.time_ms, tel.x, tel.y)
            if frame is not None:
                self.link.log(frame)
            self._statustext(mavlink.MAV_SEVERITY_WARNING, f"qnav: telemetry stale {age:.1f}s, holding")
        if (
            opts.resend_hz > 0
            and not self.lockstep
            and self._last_setpoint is not None
            and now - self._last_send >= 1.0 / opts.resend_hz
        ):
            t, north, east, down = self._last_setpoint
            frame = self._packer.pack(t, north, east, down)
            self.link.write(frame)
            self.link.log(frame)
            self._last_send = now
        if now - self.vehicle.heartbeat_wall > opts.heartbeat_timeout_s:
            self._end("link_lost", f"no vehicle heartbeat for {opts.heartbeat_timeout_s:g} s")

    def _next_timeout(self) -> float:
        now = time.monotonic()
        due = [self._last_heartbeat_out + 1.0]
        if self.engaged:
            opts = self.options
            if opts.resend_hz > 0 and not self.lockstep and self._last_setpoint is not None:
                due.append(self._last_send + 1.0 / opts.resend_hz)
            if not self._holding_stale:
                due.append(self.telemetry.position_wall + opts.telemetry_timeout_s)
            due.append(self.vehicle.heartbeat_wall + opts.heartbeat_timeout_s)
        return min(max(0.0, min(due) - now), 0.1)

    # ----------------------------------------------------------------------------------- phases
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

    def _request_autopilot_version(self) -> None:
        """MAV_CMD_REQUEST_MESSAGE AUTOPILOT_VERSION to the vehicle (its ack and reply come via _poll)."""
        v = self.vehicle
        self._pending_acks.pop(mavlink.MAV_CMD_REQUEST_MESSAGE, None)
        self.link.send_one(
            self.link.encoder.command_long_encode(
                v.system_id,
                v.component_id,
                mavlink.MAV_CMD_REQUEST_MESSAGE,
                0,
                mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                0,
                0,
                0,
                0,
                0,
                0,
            )
        )

    def _version_pending(self) -> bool:
        """True while AUTOPILOT_VERSION may still come (not received, request not refused)."""
        ack = self._pending_acks.get(mavlink.MAV_CMD_REQUEST_MESSAGE)
        return not self.vehicle.version_seen and (ack is None or ack == mavlink.MAV_RESULT_ACCEPTED)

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
        self._pending_acks.pop(mavlink.MAV_CMD_REQUEST_MESSAGE, None)
        self._check_vehicle_map()
        params = self.vehicle_params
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

    def _wait_ready(self) -> None:
        deadline = time.monotonic() + self.options.connect_timeout_s
        tel = self.telemetry
        while not (tel.have_position and tel.have_ranges and self.goal is not None):
            if time.monotonic() > deadline:
                missing = [
                    w
                    for w, ok in (
                        ("LOCAL_POSITION_NED", tel.have_position),
                        ("8 DISTANCE_SENSOR (orientations yaw 0..315)", tel.have_ranges),
                        ("a goal (--goal X,Y or the vehicle's DEBUG_VECT GOAL)", self.goal is not None),
                    )
                    if not ok
                ]
                raise RunError(
                    f"vehicle {self.vehicle.system_id} sent no {', no '.join(missing)} within "
                    f"{self.options.connect_timeout_s:g} s"
                )
            self._timers()
            self._poll(min(0.1, max(0.0, deadline - time.monotonic())))
        if self.goal_source is not None and not self.goals:
            self.goals.append([0, round(self.goal[0], 4), round(self.goal[1], 4), self.goal_source])

    def _warm_up(self) -> None:
        """Run the ONNX session on states like the real ones before anything is armed."""
        tel = self.telemetry
        S.fill_state(self.runner.state, tel.x, tel.y, tel.ranges, tel.obstacles(), *self.goal)
        current = self.runner.state.copy()
        self.runner.warm_up(current, rounds=300)
        self._timers()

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
                raise RunError(f"vehicle refused {'OFFBOARD' if v.is_px4 else 'GUIDED'}: {_result_name(result)}")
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
                why = "EKF has no position yet" if not ekf_ok else _result_name(last)
                hint = f" (vehicle says: {v.texts[-1]})" if v.texts else ""
                raise RunError(f"vehicle did not arm within {self.options.arm_timeout_s:g} s: {why}{hint}")
            end = time.monotonic() + 1.0
            while time.monotonic() < end:
                self._poll(0.05)
                self._timers()

    def _loop(self) -> None:
        while self.outcome is None:
            self._poll(self._next_timeout())
            self._timers()

    # ------------------------------------------------------------------------------------ ends
    def _end(self, outcome: str, detail: str = "") -> None:
        if self.outcome is None:
            self.outcome, self.outcome_detail = outcome, detail

    def _check_end(self) -> None:
        """Decide whether the vehicle or the sim ended the run (after a batch of messages)."""
        if self.outcome is not None:
            return
        tel = self.telemetry
        if (
            self.goal is not None
            and tel.have_position
            and math.hypot(tel.x - self.goal[0], tel.y - self.goal[1]) <= self.goal_radius
        ):
            self._end("goal")
        elif self._goal_event:
            self._end("goal", "reported by the vehicle")
        elif self._end_events:
            self._end(*self._end_events[0])
        elif self._left_mode:
            self._end(
                "takeover",
                f"vehicle left {'OFFBOARD' if self.vehicle.is_px4 else 'GUIDED'} "
                f"(custom mode {self.vehicle.custom_mode})",
            )
        elif self._disarmed:
            self._end("disarmed")
        elif self.options.max_steps is not None and self.steps >= self.options.max_steps:
            self._end("max_steps", f"{self.options.max_steps} steps")

    # ------------------------------------------------------------------------------- the step
    def _step(self, rx_ns: int, decoded_ns: int) -> None:
        """One planner step on the current telemetry and its bookkeeping (the hot path is in StepPlanner)."""
        tel = self.telemetry
        x, y = tel.x, tel.y
        t_ms = tel.time_ms
        self._stepped_ms = t_ms
        planner = self.planner
        if tel.sensors_fresh(self.options.telemetry_timeout_s * 1000.0):
            obstacles = tel.obstacles()
            if len(obstacles) > self.max_tracked:
                self._more_tracked(len(obstacles))
            tx, ty, action = planner.plan(x, y, tel.ranges, obstacles, self.goal[0], self.goal[1], rx_ns)
            if action < 0:
                self.holds[planner.hold_reason] += 1
        else:
            tx, ty, action = x, y, -1
            planner.inference_ns = 0
            self.holds["stale"] += 1
        frame = planner.setpoint(t_ms, tx, ty, tel.down)
        if frame is not None:
            self.link.write(frame)
            self._last_setpoint = (t_ms, *planner.last_ned, tel.down)
            self._last_send = time.monotonic()
        t_out = time.perf_counter_ns()
        self._holding_stale = False
        self.steps += 1
        step_ns = t_out - rx_ns
        if step_ns > self.budget_ns:
            self.late += 1
        self.latency.record(step_ns, t_out - decoded_ns, planner.inference_ns)
        if frame is not None:
            self.link.log(frame)
        self.path.append([self.steps, t_ms, round(x, 4), round(y, 4), action])
        if self.options.progress is not None:
            g = self.goal
            dist = math.hypot(x - g[0], y - g[1])
            self.options.progress(Progress(self.steps, t_ms, (x, y), g, dist, action, step_ns / 1000.0))

    def _more_tracked(self, n: int) -> None:
        """A step saw ``n`` tracks, more than any before: the notice, once, when it exceeds training's."""
        trained = self.meta.max_trained_balls
        if self.max_tracked <= trained < n and self.options.notice is not None:
            self.options.notice(obstacle_notice(n, trained))
        self.max_tracked = n

    # --------------------------------------------------------------------------------- summary
    def summary(self) -> dict:
        from qnav.core.version import qnav_version

        v = self.vehicle
        link = self.link
        tlog = getattr(link, "tlog", None)
        return {
            "format": RUN_SUMMARY_FORMAT,
            "qnav_version": qnav_version(),
            "model": {
                "path": str(self.policy.path),
                "map_name": self.meta.map_name,
                "map_hash": self.meta.map_hash,
                "train_config_hash": self.meta.train_config_hash,
            },
            "connection": link.url,
            "vehicle": {
                "system_id": v.system_id,
                "component_id": v.component_id,
                "autopilot": v.autopilot,
                "type": v.mav_type,
                "heartbeats": v.heartbeats,
                "map_hash": v.map_hash,
                "params": self.vehicle_params,
            },
            "lockstep": self.lockstep,
            "loop_guard": self.guard is not None,
            "outcome": self.outcome,
            "outcome_detail": self.outcome_detail,
            "steps": self.steps,
            "start_px": self.path[0][2:4] if self.path else None,
            "final_px": [round(self.telemetry.x, 4), round(self.telemetry.y, 4)]
            if self.telemetry.have_position
            else None,
            "goal_px": None if self.goal is None else [round(self.goal[0], 4), round(self.goal[1], 4)],
            "goal_radius_px": self.goal_radius,
            "goals": self.goals,
            "obstacles": {
                "max_tracked": self.max_tracked,
                "max_trained": self.meta.max_trained_balls,
                "more_than_trained": self.max_tracked > self.meta.max_trained_balls,
                "state_slots": S.N_OBSTACLE_SLOTS,
            },
            "budget_ms": self.options.budget_ms,
            "latency_us": self.latency.summary(),
            "misses": {
                "hold_over_budget": self.holds["budget"],
                "hold_inference_failed": self.holds["inference"],
                "setpoint_after_budget": self.late,
            },
            "failsafes": {"stale_holds": self.holds["stale"], "stale_events": self.stale_events},
            "sanitised": dict(self.telemetry.sanitised),
            "link": link.stats.as_dict(),
            "signing": None if getattr(link, "verifier", None) is None else dict(link.verifier.stats.counts),
            "vehicle_events": [list(e) for e in v.events[-50:]],
            "vehicle_texts": v.texts[-20:],
            "path": self.path,
            "tlog": None if tlog is None else tlog.path.name,
            "started_unix": round(self.started_wall, 3),
            "duration_s": round(time.time() - self.started_wall, 3),
        }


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


def _result_name(result: int | None) -> str:
    if result is None:
        return "no COMMAND_ACK"
    entry = mavlink.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else f"result {result}"
