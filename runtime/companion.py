"""The companion loop of ``qnav run``: telemetry in, the DQN planner under a latency budget, setpoints out.

Sequence (docs/model.md, "Export and runtime"; docs/runtime.md):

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
   (pilot takeover: no more setpoints), disarmed, heartbeat lost, the world's sensors lost
   (``world_timeout_s``), or the sim reported a collision or timeout. An abnormal end (collision, timeout,
   world or link lost, a runtime error) commands HOLD before stopping unless ``abnormal_end`` is "leave"; a
   takeover or a disarm hands the vehicle back untouched. A summary (steps, outcome, latency percentiles,
   misses, failsafes) is returned and written.

World ownership: range sensors, obstacles and the DEBUG_VECT goal are taken only from the component that
owns the world — the perception component (158) once it is heard, else the vehicle — so an autopilot that
re-sends what it hears, or its own range finder, never feeds the state.

Failsafes: telemetry older than ``telemetry_timeout_s`` → a hold setpoint (the last confirmed position)
and a STATUSTEXT, repeated until fresh telemetry arrives; a failed or non-finite inference, or a step
that is over budget when its action is chosen → a hold setpoint, counted; sensor values that are not
finite or out of range are sanitised and counted; a setpoint is never non-finite.
"""


from __future__ import annotations

import math
import time

import numpy as np
from qnav.core import state as S
from qnav.core.frames import MapFrame
from qnav.link import protocol
from qnav.link.dialect import mavlink
from qnav.link.notices import NoticeLimiter
from qnav.runtime.handshake import VehicleHandshake, VehicleState, obstacle_notice, result_name
from qnav.runtime.loop_guard import LoopGuard
from qnav.runtime.options import (
    HANDED_BACK_ENDS,
    NORMAL_ENDS,
    REWARM_MS,
    RUN_SUMMARY_FORMAT,
    SIM_PARAMS,
    Progress,
    RunError,
    RunOptions,
)
from qnav.runtime.policy import OnnxPolicy
from qnav.runtime.step import StepPlanner
from qnav.runtime.steplog import StepLog
from qnav.runtime.telemetry import LatencyRecorder, Telemetry, finite

#: The run summary keeps the first goal and at most this many in all (a GCS may change the goal without end).
MAX_GOAL_RECORDS = 256
_POSITION = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
_RANGE = mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR
_BALL = mavlink.MAVLINK_MSG_ID_OBSTACLE_DISTANCE_3D
_PERCEPTION = protocol.PERCEPTION_COMPONENT_ID
#: The messages every step reads (the world's sensors and the vehicle's position): :meth:`Companion._handle`
#: takes them first. The world's (all but the position) count only from the component that owns the world.
_STEP_IDS = frozenset({_POSITION, _RANGE, _BALL, mavlink.MAVLINK_MSG_ID_DEBUG_VECT})


#: Telemetry periods (s) between which the step is warmed up before the next arrival (the live loop's
#: 10 Hz is in; a lockstep or burst rate, or a gap, is not).
WARM_MIN_PERIOD_S = 0.005
WARM_MAX_PERIOD_S = 1.0
#: The warm-up's period is the median of this many of the last intervals between positions.
WARM_INTERVALS = 5


class Companion(VehicleHandshake):
    """One run of the planner against one vehicle (see the module docstring)."""

    def __init__(self, policy: OnnxPolicy, link, options: RunOptions | None = None, path: StepLog | None = None):
        """``path``: the per-step record to append to (:mod:`qnav.runtime.steplog`; default: in memory only)."""
        self.policy = policy
        self.meta = policy.metadata
        self.link = link
        self.options = options = (options or RunOptions()).validate()
        arch = self.meta.architecture or {}
        arena = options.arena_px or (float(arch.get("width", 600.0)), float(arch.get("height", 600.0)))
        if options.goal_px is not None and not (0.0 <= options.goal_px[0] <= arena[0]
                                                and 0.0 <= options.goal_px[1] <= arena[1]):
            raise RunError(f"--goal {options.goal_px[0]:g},{options.goal_px[1]:g} is outside the "
                           f"{arena[0]:g} x {arena[1]:g} px map")
        self.frame = MapFrame.for_map(arena[1], scale=self.meta.px_to_m, offset_ne=tuple(options.map_origin_ned))
        self.telemetry = Telemetry(self.frame, self.meta.d_max, arena, options.obstacle_max_age_ms)
        self.runner = policy.single_state_runner()
        self.guard = (
            LoopGuard(1, np.asarray(self.meta.actions, dtype=np.float64), self.meta.b_px,
                      margin=options.guard_margin_px, ball_margin=options.ball_margin_px)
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
        self.goals_dropped = 0
        self.notices = NoticeLimiter(clock=options.notice_clock)  # of the run's refusals (docs/runtime.md, Bounds)
        self.latency = LatencyRecorder()
        self.path = StepLog() if path is None else path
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
        #: Telemetry period (s, the median of the last intervals between positions) and when the warm-up is due.
        self._period_s: float | None = None
        self._intervals: list[float] = []  # the last WARM_INTERVALS intervals between positions (s)
        self._last_position_wall = -math.inf
        self._warm_due = math.inf
        self.warmups = 0
        #: Waypoint mode: the last step's target (None after a hold) and when it was sent.
        self._waypoint: tuple[float, float] | None = None
        self._waypoint_from = (0.0, 0.0)
        self._waypoint_wall = -math.inf
        self.waypoint_timeouts = 0
        self._holding_stale = False
        self._goal_event = False
        self._end_events: list[tuple[str, str]] = []
        self._left_mode = False
        self._disarmed = False
        #: COMMAND_ACK results by (component, command), kept only for the commands being waited for.
        self._pending_acks: dict[tuple[int, int], int] = {}
        self._awaited_acks: set[tuple[int, int]] = set()
        #: A perception component (qnav sim --perception) has been heard: it owns the world.
        self.perception_seen = False
        #: qnav's parameters came from a perception component (then its AUTOPILOT_VERSION names the map).
        self.params_from_perception = False
        #: The COMMAND_ACK result of the HOLD commanded at the end (None: none commanded or no answer).
        self.hold_result: int | None = None
        self.ignored_world_messages = 0
        self.started_wall = time.time()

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
        except Exception as exc:
            if self.engaged:
                self._end("error", f"{type(exc).__name__}: {exc}")
            raise
        finally:
            if self.engaged and self._should_hold():
                self._command_hold()
        return self.summary()

    def _should_hold(self) -> bool:
        """Whether the end of this run commands HOLD (see the module docstring)."""
        if self.outcome in NORMAL_ENDS:
            return True
        if self.outcome in HANDED_BACK_ENDS:
            return False
        return self.options.abnormal_end == "hold"

    @property
    def world_component(self) -> int:
        """The component whose range sensors, obstacles and goal are taken."""
        return protocol.PERCEPTION_COMPONENT_ID if self.perception_seen else self.vehicle.component_id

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
        for k in range(len(batch) - 1, -1, -1):  # from the end: a world set ends with its position
            if batch[k].msg.get_msgId() == _POSITION:
                last_lpn = k
                break
        fresh = False
        for k, inc in enumerate(batch):
            try:
                fresh |= self._handle(inc.msg, inc.t_ns)
            except Exception:  # a message no handler foresaw must never end the run
                self.telemetry._count("message_handler_error")
            if k == last_lpn and fresh and not self.lockstep:
                self._time_position(self.telemetry.position_wall)
            if k == last_lpn and fresh and self.engaged and self.outcome is None:
                decoded_ns = time.perf_counter_ns()
                self._check_end()
                if self.outcome is None and self._step_due():
                    self._step(self.telemetry.position_rx_ns, decoded_ns)
                fresh = False
        if self.engaged and self.outcome is None:
            self._check_end()

    def _handle(self, msg, rx_ns: int) -> bool:
        """Handle one message; True for a new position of the vehicle."""
        mid = msg.get_msgId()
        if mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            self._on_heartbeat(msg)
            return False
        v = self.vehicle
        if not v.known or msg.get_srcSystem() != v.system_id:
            if mid == mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED:
                self._on_goal_message(msg)
            return False
        src_comp = msg.get_srcComponent()
        if src_comp == _PERCEPTION:
            self.perception_seen = True
        if mid in _STEP_IDS:  # the step's own messages, the bulk of the traffic: first, in one branch
            tel = self.telemetry
            if mid == _POSITION:
                return tel.on_position(msg, rx_ns) and msg.time_boot_ms > self._stepped_ms
            if src_comp != self.world_component:
                self.ignored_world_messages += 1  # an echo, or a sensor of the autopilot's own
            elif mid == _RANGE:
                tel.on_distance(msg)
            elif mid == _BALL:
                tel.on_obstacle(msg)
            elif tel.on_goal_vect(msg) and self.options.goal_px is None:
                self._set_goal(tel.vehicle_goal, "vehicle")
            elif tel.goal_radius is not None:
                self.goal_radius = tel.goal_radius
            return False
        if mid == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            if src_comp == protocol.VEHICLE_COMPONENT_ID:
                self.telemetry.on_attitude(msg)
        elif mid == mavlink.MAVLINK_MSG_ID_STATUSTEXT:
            self._on_statustext(msg)
        elif mid == mavlink.MAVLINK_MSG_ID_COMMAND_ACK:
            key = (src_comp, int(msg.command))
            if key in self._awaited_acks and protocol.targets_us(msg, self.link.system_id, self.link.component_id):
                self._pending_acks[key] = int(msg.result)
        elif mid == mavlink.MAVLINK_MSG_ID_PARAM_VALUE:
            name = (
                msg.param_id.rstrip("\x00")
                if isinstance(msg.param_id, str)
                else msg.param_id.decode(errors="replace").rstrip("\x00")
            )
            if finite(msg.param_value):
                self.vehicle_params[name] = float(msg.param_value)
                if src_comp == protocol.PERCEPTION_COMPONENT_ID and name in SIM_PARAMS:
                    self.params_from_perception = True
        elif mid == mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED:
            self._on_goal_message(msg)
        elif mid == mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT:
            v.ekf_flags = int(msg.flags)
        elif mid == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION and src_comp in (
            v.component_id, protocol.PERCEPTION_COMPONENT_ID
        ):
            v.versions_seen.add(src_comp)
            tag = protocol.decode_map_uid2(msg.uid2)
            if tag is not None:
                v.map_hash = tag
        return False

    def _set_goal(self, goal: tuple[float, float] | None, source: str) -> None:
        if goal is None or goal == self.goal:
            return
        self.goal = (float(goal[0]), float(goal[1]))
        self.goal_source = source
        self._goal_event = False
        self.goals.append([self.steps, round(self.goal[0], 4), round(self.goal[1], 4), source])
        if len(self.goals) > MAX_GOAL_RECORDS:  # the first goal and the newest ones are kept
            del self.goals[1]
            self.goals_dropped += 1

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
            self._waypoint = None  # the vehicle holds where it is: the next position gets a step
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
        elif now - tel.position_wall <= opts.telemetry_timeout_s and now - tel.ranges_wall > opts.world_timeout_s:
            self._end("world_lost", f"no range sensors for {opts.world_timeout_s:g} s while the vehicle reports")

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
            due.append(self.telemetry.ranges_wall + opts.world_timeout_s)
            due.append(self._warm_due)
        return min(max(0.0, min(due) - now), 0.1)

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
                        ("goal (--goal X,Y, or the vehicle's DEBUG_VECT GOAL)", self.goal is not None),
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

    def _loop(self) -> None:
        while self.outcome is None:
            self._poll(self._next_timeout())
            self._timers()
            if time.monotonic() >= self._warm_due:
                self._warm()
                self._spin()

    def _step_due(self) -> bool:
        """Whether a new position gets a step: always, or in waypoint mode once the vehicle is within the
        radius of the last target or as far along its move (or that target is older than the waypoint
        timeout)."""
        radius = self.options.waypoint_radius_px
        target = self._waypoint
        if radius <= 0.0 or self.lockstep or target is None:
            return True
        tel = self.telemetry
        if math.hypot(tel.x - target[0], tel.y - target[1]) <= radius:
            return True
        # ... or it has come as far along the move as that, beside the target (a car that cannot turn onto
        # it would otherwise circle it): past the line across the move R before the target
        (fx, fy), (tx, ty) = self._waypoint_from, target
        length = math.hypot(tx - fx, ty - fy)
        if length > 0.0 and ((tel.x - fx) * (tx - fx) + (tel.y - fy) * (ty - fy)) / length >= length - radius:
            return True
        if time.monotonic() - self._waypoint_wall >= self.options.waypoint_timeout_s:
            self.waypoint_timeouts += 1
            return True
        return False

    def _time_position(self, arrived: float) -> None:
        """A new position arrived at ``arrived`` (monotonic s), engaged or not: the telemetry's period is the
        median of the last few intervals between positions, known before the first step and moved by no single
        late datagram; a gap or a burst outside the warm-up's periods starts it again."""
        dt = arrived - self._last_position_wall
        self._last_position_wall = arrived
        intervals = self._intervals
        if not WARM_MIN_PERIOD_S <= dt <= WARM_MAX_PERIOD_S:
            intervals.clear()
            self._period_s = None
            return
        intervals.append(dt)
        if len(intervals) > WARM_INTERVALS:
            del intervals[0]
        self._period_s = sorted(intervals)[len(intervals) // 2]  # the median (the upper one of an even count)

    def _schedule_warm(self, arrived: float) -> None:
        """After a step on telemetry that arrived at ``arrived`` (monotonic s): when to warm up for the next."""
        lead = self.options.warm_lead_ms / 1000.0
        self._warm_due = math.inf
        if lead <= 0.0 or self.lockstep or self._period_s is None:
            return
        if self._period_s > 4.0 * lead:  # at a faster rate the caches are still warm from the last step
            self._warm_due = arrived + self._period_s - lead

    def _spin(self) -> None:
        """After the warm-up: poll without sleeping until the telemetry comes or ``spin_ms`` has passed, so that
        the core stays awake and its caches warm (a sleeping virtual CPU's core serves others meanwhile); every
        ``REWARM_MS`` the student network runs again without effect."""
        spin = self.options.spin_ms / 1000.0
        if spin <= 0.0:
            return
        steps, deadline = self.steps, time.monotonic() + spin
        rewarm = REWARM_MS / 1000.0
        warmed = time.monotonic()
        while self.outcome is None and self.steps == steps:
            self._poll(0.0)
            now = time.monotonic()
            if now >= deadline:
                break
            if self.steps == steps and now - warmed >= rewarm:  # keep the student's weights in the caches
                self.planner.rewarm()
                warmed = time.monotonic()

    def _warm(self) -> None:
        """The step once on the last telemetry, without effect, just before the next is due."""
        self._warm_due = math.inf
        tel = self.telemetry
        if self.planner is None or self.goal is None or self.outcome is not None:
            return
        self.link.warm()
        self.planner.warm(tel.x, tel.y, tel.ranges, tel.obstacles(), self.goal[0], self.goal[1])
        self.warmups += 1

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
            v = self.vehicle
            self._end(
                "takeover",
                f"vehicle left {'OFFBOARD' if v.is_px4 else 'GUIDED'} for "
                f"{protocol.mode_name(v.autopilot, v.custom_mode)}",
            )
        elif self._disarmed:
            self._end("disarmed")
        elif self.options.max_steps is not None and self.steps >= self.options.max_steps:
            self._end("max_steps", f"{self.options.max_steps} steps")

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
        self._waypoint = (tx, ty) if action >= 0 else None
        self._waypoint_from = (x, y)
        self._waypoint_wall = time.monotonic()
        self._schedule_warm(tel.position_wall)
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
            self.options.progress(Progress(self.steps, t_ms, (x, y), g, dist, action, step_ns / 1000.0,
                                           (t_out - decoded_ns) / 1000.0, planner.inference_ns / 1000.0))

    def _more_tracked(self, n: int) -> None:
        """A step saw ``n`` tracks, more than any before: the notice, once, when it exceeds training's."""
        trained = self.meta.max_trained_balls
        if self.max_tracked <= trained < n and self.options.notice is not None:
            self.options.notice(obstacle_notice(n, trained))
        self.max_tracked = n

    def _fallback_summary(self) -> dict | None:
        """A model with a fallback (core/fallback.py): on how many of the steps' inferences its teacher ran."""
        named = self.policy.fallback_summary()
        if named is None:
            return None
        return named | {"inferences": self.runner.runs, "teacher_ran": self.runner.fallback_runs}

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
                "fallback": self._fallback_summary(),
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
            "end_hold": None if self.hold_result is None else result_name(self.hold_result),
            "steps": self.steps,
            "start_px": self.path[0][2:4] if self.path else None,
            "final_px": [round(self.telemetry.x, 4), round(self.telemetry.y, 4)]
            if self.telemetry.have_position
            else None,
            "goal_px": None if self.goal is None else [round(self.goal[0], 4), round(self.goal[1], 4)],
            "goal_radius_px": self.goal_radius,
            "goals": self.goals,
            "goals_dropped": self.goals_dropped,
            "obstacles": {
                "max_tracked": self.max_tracked,
                "max_trained": self.meta.max_trained_balls,
                "more_than_trained": self.max_tracked > self.meta.max_trained_balls,
                "state_slots": S.N_OBSTACLE_SLOTS,
            },
            "budget_ms": self.options.budget_ms,
            "latency_us": self.latency.summary(),
            "warmups": self.warmups,
            "waypoint": {"radius_px": self.options.waypoint_radius_px, "timeouts": self.waypoint_timeouts},
            "misses": {
                "hold_over_budget": self.holds["budget"],
                "hold_inference_failed": self.holds["inference"],
                "setpoint_after_budget": self.late,
            },
            "failsafes": {"stale_holds": self.holds["stale"], "stale_events": self.stale_events},
            "sanitised": dict(self.telemetry.sanitised),
            "motion": self.telemetry.motion_summary(),
            "world": {
                "component": self.world_component if v.known else None,
                "ignored_from_other_components": self.ignored_world_messages,
            },
            "link": link.stats.as_dict(),
            "signing": None if getattr(link, "verifier", None) is None else dict(link.verifier.stats.counts),
            "vehicle_events": [list(e) for e in v.events[-50:]],
            "vehicle_texts": v.texts[-20:],
            "path": self.path.rows,
            "tlog": None if tlog is None else tlog.path.name,
            "started_unix": round(self.started_wall, 3),
            "duration_s": round(time.time() - self.started_wall, 3),
        }
