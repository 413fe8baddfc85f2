"""The companion loop of ``qnav run``: telemetry in, the DQN planner under a latency budget, setpoints out.

Sequence (docs/model.md, "Export and runtime"; docs/runtime.md), as :meth:`Companion.run` reads:

1. **connect** (:meth:`Handshake.connect <qnav.runtime.handshake.Handshake.connect>`) — heartbeat as a companion
   computer (compid 191, MAV_TYPE_ONBOARD_CONTROLLER) and wait for the vehicle's HEARTBEAT (the first one whose
   autopilot is not MAV_AUTOPILOT_INVALID);
2. **check** (``Handshake.check``) — ask the vehicle's system for qnav sim's parameters (SIM_SCALE, SIM_D_MAX,
   SIM_GOAL_RADIUS, SIM_LOCKSTEP; a real autopilot simply does not answer) and the vehicle for
   AUTOPILOT_VERSION (MAV_CMD_REQUEST_MESSAGE; qnav sim names its map in uid2,
   :func:`qnav.link.protocol.decode_map_uid2`), and refuse a model whose metadata does not fit; nothing
   is armed, switched or set before this passed;
3. **ready** — wait for a position, the 8 range sensors and a goal (``--goal`` or the vehicle's
   DEBUG_VECT "GOAL"); warm the ONNX session up;
4. **engage** (``Handshake.engage``) — ArduPilot: GUIDED, then arm (retried while the autopilot says it is not
   ready, e.g. EKF still converging); PX4: stream hold setpoints for a second, OFFBOARD, arm;
5. **loop** — per LOCAL_POSITION_NED (sent last in a step, so the step's sensor set is complete), one
   :meth:`Stepper.step <qnav.runtime.stepper.Stepper.step>`: the state, Q-values, the loop-guarded action
   (:meth:`~qnav.runtime.loop_guard.LoopGuard.choose_one`, the planner ``qnav eval`` measures), setpoint
   ``q + B·a`` → LOCAL_NED → SET_POSITION_TARGET_LOCAL_NED (:class:`~qnav.runtime.step.StepPlanner`); the
   setpoint is re-sent at ``resend_hz`` between steps (not in the sim's lockstep mode, where every setpoint is a
   step);
6. **stop** (:class:`~qnav.runtime.ends.RunEnd`) — at the goal (HOLD), at ``max_steps`` (HOLD), or when the
   vehicle ends it: left GUIDED (pilot takeover: no more setpoints), disarmed, heartbeat lost, the world's
   sensors lost (``world_timeout_s``), or the sim reported a collision or timeout. An abnormal end (collision,
   timeout, world or link lost, a runtime error) commands HOLD before stopping unless ``abnormal_end`` is
   "leave"; a takeover or a disarm hands the vehicle back untouched. A summary (steps, outcome, latency
   percentiles, misses, failsafes) is returned and written.

The :class:`Companion` receives and dispatches the messages, runs the timers and keeps the goal; it talks to
the vehicle through a :class:`~qnav.runtime.vehicle.Commander` and knows it as a
:class:`~qnav.runtime.vehicle.VehicleState`.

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
from qnav.runtime.ends import RunEnd
from qnav.runtime.handshake import Handshake
from qnav.runtime.loop_guard import LoopGuard
from qnav.runtime.options import REWARM_MS, RUN_SUMMARY_FORMAT, RunError, RunOptions
from qnav.runtime.policy import OnnxPolicy
from qnav.runtime.steplog import StepLog
from qnav.runtime.stepper import Stepper
from qnav.runtime.telemetry import Telemetry, finite
from qnav.runtime.vehicle import Commander, VehicleState, result_name
from qnav.runtime.vehicle_guard import vehicle_guard_of, vehicle_guard_summary

#: The run summary keeps the first goal and at most this many in all (a GCS may change the goal without end).
MAX_GOAL_RECORDS = 256
_HEARTBEAT = mavlink.MAVLINK_MSG_ID_HEARTBEAT
_POSITION = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
_RANGE = mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR
_BALL = mavlink.MAVLINK_MSG_ID_OBSTACLE_DISTANCE_3D
_GOAL_TARGET = mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED
_PERCEPTION = protocol.PERCEPTION_COMPONENT_ID
#: The messages every step reads (the world's sensors and the vehicle's position): :meth:`Companion.handle`
#: takes them first. The world's (all but the position) count only from the component that owns the world.
_STEP_IDS = frozenset({_POSITION, _RANGE, _BALL, mavlink.MAVLINK_MSG_ID_DEBUG_VECT})


class Companion:
    """One run of the planner against one vehicle (see the module docstring)."""

    def __init__(self, policy: OnnxPolicy, link, options: RunOptions | None = None, path: StepLog | None = None):
        """``path``: the per-step record to append to (:mod:`qnav.runtime.steplog`; default: in memory only)."""
        self.policy = policy
        self.meta = meta = policy.metadata
        self.link = link
        self.options = options = (options or RunOptions()).validate()
        arch = meta.architecture or {}
        arena = options.arena_px or (float(arch.get("width", 600.0)), float(arch.get("height", 600.0)))
        if options.goal_px is not None and not (0.0 <= options.goal_px[0] <= arena[0]
                                                and 0.0 <= options.goal_px[1] <= arena[1]):
            raise RunError(f"--goal {options.goal_px[0]:g},{options.goal_px[1]:g} is outside the "
                           f"{arena[0]:g} x {arena[1]:g} px map")
        self.frame = MapFrame.for_map(arena[1], scale=meta.px_to_m, offset_ne=tuple(options.map_origin_ned))
        self.telemetry = Telemetry(self.frame, meta.d_max, arena, options.obstacle_max_age_ms)
        self.runner = policy.single_state_runner()
        self.guard = (
            LoopGuard(1, np.asarray(meta.actions, dtype=np.float64), meta.b_px,
                      margin=options.guard_margin_px, ball_margin=options.ball_margin_px)
            if options.loop_guard and options.vehicle_guard is None  # the vehicle guard replaces it on a car
            else None
        )
        self.moves = (meta.b_px * np.asarray(meta.actions, dtype=np.float64)).tolist()
        self.vehicle = VehicleState()
        self.commands = Commander(link, self.vehicle, options.command_timeout_s, self.poll, self.tick)
        self.handshake = Handshake(link, options, self.vehicle, self.commands, self.poll, self.tick)
        self.stepper = Stepper(self.telemetry, link, options, self.runner, self.guard, self.moves,
                               meta.max_trained_balls, StepLog() if path is None else path,
                               vehicle_guard_of(options, meta))
        self.end = RunEnd(options)
        self.engaged = False
        self.goal: tuple[float, float] | None = options.goal_px
        self.goal_source = "--goal" if options.goal_px is not None else None
        self.goal_radius = float(meta.goal_radius)
        self.goals: list[list] = []
        self.goals_dropped = 0
        self.notices = NoticeLimiter(clock=options.notice_clock)  # of the run's refusals (docs/runtime.md, Bounds)
        #: A perception component (qnav sim --perception) has been heard: it owns the world.
        self.perception_seen = False
        self.ignored_world_messages = 0
        self.started_wall = time.time()

    # ------------------------------------------------------------------------------------------ the run
    def run(self) -> dict:
        """Engage, drive until an outcome, stop the vehicle as the outcome says; returns the summary (also
        written to the log). SIGINT/SIGTERM (KeyboardInterrupt) ends the run as ``interrupted``; a runtime error
        once engaged as ``error``, raised again after the vehicle was stopped."""
        try:
            self._engage()
            self._loop()
        except KeyboardInterrupt:
            self.end.record("interrupted")
        except Exception as exc:
            if self.engaged:
                self.end.record("error", f"{type(exc).__name__}: {exc}")
            raise
        finally:
            if self.engaged:
                self.end.stop_vehicle(self.commands, self.vehicle)
        return self.summary()

    def _engage(self) -> None:
        """Connect, check, get ready, engage, and the first step (the module docstring's 1–4)."""
        handshake, stepper = self.handshake, self.stepper
        handshake.connect()
        stepper.bind(self.vehicle.system_id, self.vehicle.component_id)
        handshake.check(self.meta, self.policy.path)
        params = self.vehicle.params
        if "SIM_GOAL_RADIUS" in params:
            self.goal_radius = params["SIM_GOAL_RADIUS"]
        if self.options.lockstep is None:
            stepper.lockstep = params.get("SIM_LOCKSTEP", 0.0) == 1.0
        self._wait_ready()
        self._warm_up()
        handshake.engage(stepper.send_hold)
        self.engaged = True
        self.telemetry.position_wall = time.monotonic()
        # The first step uses the telemetry already here (in lockstep no new one comes before a setpoint).
        now_ns = time.perf_counter_ns()
        self._check_end()
        if self.end.outcome is None:
            stepper.step(self.goal, now_ns, now_ns)

    def _wait_ready(self) -> None:
        """Wait for a position, the 8 range sensors and a goal (``connect_timeout_s``)."""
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
            self.tick()
            self.poll(min(0.1, max(0.0, deadline - time.monotonic())))
        if self.goal_source is not None and not self.goals:
            self.goals.append([0, round(self.goal[0], 4), round(self.goal[1], 4), self.goal_source])

    def _warm_up(self) -> None:
        """Run the ONNX session on states like the real ones before anything is armed."""
        tel = self.telemetry
        S.fill_state(self.runner.state, tel.x, tel.y, tel.ranges, tel.obstacles(), *self.goal)
        current = self.runner.state.copy()
        self.runner.warm_up(current, rounds=300)
        self.tick()

    def _loop(self) -> None:
        """Receive and step until an outcome; the warm-up and the spin before the next telemetry is due."""
        stepper = self.stepper
        while self.end.outcome is None:
            self.poll(self._next_timeout())
            self.tick()
            if time.monotonic() >= stepper.pacing.warm_due:
                stepper.warm(self.goal if self.end.outcome is None else None)
                self._spin()

    def _spin(self) -> None:
        """After the warm-up: poll without sleeping until the telemetry comes or ``spin_ms`` has passed, so that
        the core stays awake and its caches warm (a sleeping virtual CPU's core serves others meanwhile); every
        ``REWARM_MS`` the student network runs again without effect."""
        spin = self.options.spin_ms / 1000.0
        if spin <= 0.0:
            return
        stepper = self.stepper
        steps, deadline = stepper.steps, time.monotonic() + spin
        rewarm = REWARM_MS / 1000.0
        warmed = time.monotonic()
        while self.end.outcome is None and stepper.steps == steps:
            self.poll(0.0)
            now = time.monotonic()
            if now >= deadline:
                break
            if stepper.steps == steps and now - warmed >= rewarm:  # keep the student's weights in the caches
                stepper.rewarm()
                warmed = time.monotonic()

    def _check_end(self) -> None:
        """Whether the goal, the vehicle or the sim ended the run (after a batch of messages, before a step)."""
        end = self.end
        if end.outcome is not None:
            return
        tel, goal = self.telemetry, self.goal
        at_goal = (goal is not None and tel.have_position
                   and math.hypot(tel.x - goal[0], tel.y - goal[1]) <= self.goal_radius)
        end.check(at_goal, self.stepper.steps, self.vehicle)

    # ------------------------------------------------------------------------------ receiving and timers
    @property
    def world_component(self) -> int:
        """The component whose range sensors, obstacles and goal are taken."""
        return _PERCEPTION if self.perception_seen else self.vehicle.component_id

    def poll(self, timeout: float) -> None:
        """Receive for up to ``timeout`` s and handle everything; engaged, the last new position of the batch
        gets its step."""
        batch = self.link.poll(timeout)
        if not batch:
            return
        if not self.vehicle.known:  # a greeting may carry the sensors before the vehicle's HEARTBEAT
            for inc in batch:
                if inc.msg.get_msgId() == _HEARTBEAT:
                    self._on_heartbeat(inc.msg)
        last_lpn = -1
        for k in range(len(batch) - 1, -1, -1):  # from the end: a world set ends with its position
            if batch[k].msg.get_msgId() == _POSITION:
                last_lpn = k
                break
        tel, stepper, end = self.telemetry, self.stepper, self.end
        fresh = False
        for k, inc in enumerate(batch):
            try:
                fresh |= self.handle(inc.msg, inc.t_ns)
            except Exception:  # a message no handler foresaw must never end the run
                tel.count("message_handler_error")
            if k == last_lpn and fresh and not stepper.lockstep:
                stepper.pacing.time_position(tel.position_wall)
            if k == last_lpn and fresh and self.engaged and end.outcome is None:
                decoded_ns = time.perf_counter_ns()
                self._check_end()
                if end.outcome is None and stepper.due():
                    stepper.step(self.goal, tel.position_rx_ns, decoded_ns)
                fresh = False
        if self.engaged and end.outcome is None:
            self._check_end()

    def handle(self, msg, rx_ns: int) -> bool:
        """Handle one received message (``rx_ns``: when its datagram was read); True for a new position of the
        vehicle, one no step has planned on yet."""
        mid = msg.get_msgId()
        if mid == _HEARTBEAT:
            self._on_heartbeat(msg)
            return False
        v = self.vehicle
        if not v.known or msg.get_srcSystem() != v.system_id:
            if mid == _GOAL_TARGET:
                self._on_goal_message(msg)
            return False
        src_comp = msg.get_srcComponent()
        if src_comp == _PERCEPTION:
            self.perception_seen = True
        if mid in _STEP_IDS:  # the step's own messages, the bulk of the traffic: first, in one branch
            tel = self.telemetry
            if mid == _POSITION:
                return tel.on_position(msg, rx_ns) and msg.time_boot_ms > self.stepper.stepped_ms
            if src_comp != self.world_component:
                self.ignored_world_messages += 1  # an echo, or a sensor of the autopilot's own
            elif mid == _RANGE:
                tel.on_distance(msg)
            elif mid == _BALL:
                tel.on_obstacle(msg)
            elif tel.on_goal_vect(msg) and self.options.goal_px is None:
                self.set_goal(tel.vehicle_goal, "vehicle")
            elif tel.goal_radius is not None:
                self.goal_radius = tel.goal_radius
            return False
        if mid == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            if src_comp == protocol.VEHICLE_COMPONENT_ID:
                self.telemetry.on_attitude(msg)
        elif mid == mavlink.MAVLINK_MSG_ID_STATUSTEXT:
            self._on_statustext(msg)
        elif mid == mavlink.MAVLINK_MSG_ID_COMMAND_ACK:
            self.commands.on_ack(msg, src_comp)
        elif mid == mavlink.MAVLINK_MSG_ID_PARAM_VALUE:
            v.on_param(msg, src_comp)
        elif mid == _GOAL_TARGET:
            self._on_goal_message(msg)
        elif mid == mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT:
            v.ekf_flags = int(msg.flags)
        elif mid == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            v.on_version(msg, src_comp)
        return False

    def _on_heartbeat(self, msg) -> None:
        if self.vehicle.on_heartbeat(msg) and self.engaged:
            self.end.on_heartbeat(self.vehicle)

    def _on_statustext(self, msg) -> None:
        event = self.vehicle.on_statustext(msg)
        if event is not None and self.engaged:
            self.end.on_event(*event, self.vehicle)

    def tick(self) -> None:
        """The timers: the companion's heartbeat at 1 Hz; engaged, the hold on stale telemetry, the re-send, and
        the ends that time decides (the link or the world lost)."""
        now = time.monotonic()
        if now - self.commands.last_heartbeat_out >= 1.0:
            self.commands.heartbeat()
        if not self.engaged or self.end.outcome is not None:
            return
        tel, stepper = self.telemetry, self.stepper
        age = now - tel.position_wall
        if age > self.options.telemetry_timeout_s and not stepper.holding_stale:
            stepper.hold_stale(age)
            self.commands.statustext(mavlink.MAV_SEVERITY_WARNING, f"qnav: telemetry stale {age:.1f}s, holding")
        stepper.resend(now)
        self.end.check_timeouts(now, self.vehicle, tel)

    def _next_timeout(self) -> float:
        """How long the loop may wait for messages before a timer is due (at most 0.1 s)."""
        now = time.monotonic()
        due = [self.commands.last_heartbeat_out + 1.0]
        if self.engaged:
            opts, tel, stepper = self.options, self.telemetry, self.stepper
            if stepper.resends():
                due.append(stepper.resend_due())
            if not stepper.holding_stale:
                due.append(tel.position_wall + opts.telemetry_timeout_s)
            due.append(self.vehicle.heartbeat_wall + opts.heartbeat_timeout_s)
            due.append(tel.ranges_wall + opts.world_timeout_s)
            due.append(stepper.pacing.warm_due)
        return min(max(0.0, min(due) - now), 0.1)

    # ------------------------------------------------------------------------------------------ the goal
    def _on_goal_message(self, msg) -> None:
        """A goal from a GCS: SET_POSITION_TARGET_LOCAL_NED addressed to this companion (docs/runtime.md)."""
        if msg.target_component != self.link.component_id or msg.target_system not in (
            0,
            self.link.system_id,
        ):
            return
        tel = self.telemetry
        if msg.coordinate_frame != mavlink.MAV_FRAME_LOCAL_NED or not (finite(msg.x) and finite(msg.y)):
            tel.count("goal_message_invalid")
            return
        x, y = tel.fast.to_px(float(msg.x), float(msg.y))
        if not (0 <= x <= tel.width and 0 <= y <= tel.height):
            tel.count("goal_message_outside_arena")
            if self.notices.due("goal outside the map"):  # one per kind and second (qnav.link.notices)
                self.commands.statustext(mavlink.MAV_SEVERITY_WARNING, "qnav: goal outside the map, ignored")
                self.notices.settle()
            return
        self.set_goal((x, y), "gcs")
        self.commands.statustext(mavlink.MAV_SEVERITY_NOTICE, f"qnav: new goal N {msg.x:.1f} E {msg.y:.1f}")

    def set_goal(self, goal: tuple[float, float] | None, source: str) -> None:
        """Drive to ``goal`` (map px) from now on, ``source`` naming who set it; recorded (the first goal and the
        newest :data:`MAX_GOAL_RECORDS` in all)."""
        if goal is None or goal == self.goal:
            return
        self.goal = (float(goal[0]), float(goal[1]))
        self.goal_source = source
        self.end.goal_moved()
        self.goals.append([self.stepper.steps, round(self.goal[0], 4), round(self.goal[1], 4), source])
        if len(self.goals) > MAX_GOAL_RECORDS:  # the first goal and the newest ones are kept
            del self.goals[1]
            self.goals_dropped += 1

    # ------------------------------------------------------------------------------------------ the summary
    def _fallback_summary(self) -> dict | None:
        """A model with a fallback (core/fallback.py): on how many of the steps' inferences its teacher ran."""
        named = self.policy.fallback_summary()
        if named is None:
            return None
        return named | {"inferences": self.runner.runs, "teacher_ran": self.runner.fallback_runs}

    def summary(self) -> dict:
        from qnav.core.version import qnav_version

        v, link, stepper, end, tel = self.vehicle, self.link, self.stepper, self.end, self.telemetry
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
                "params": v.params,
            },
            "lockstep": stepper.lockstep,
            "loop_guard": self.guard is not None,
            "vehicle_guard": vehicle_guard_summary(self.stepper),
            "outcome": end.outcome,
            "outcome_detail": end.detail,
            "end_hold": None if end.hold_result is None else result_name(end.hold_result),
            "steps": stepper.steps,
            "start_px": stepper.path[0][2:4] if stepper.path else None,
            "final_px": [round(tel.x, 4), round(tel.y, 4)] if tel.have_position else None,
            "goal_px": None if self.goal is None else [round(self.goal[0], 4), round(self.goal[1], 4)],
            "goal_radius_px": self.goal_radius,
            "goals": self.goals,
            "goals_dropped": self.goals_dropped,
            "obstacles": {
                "max_tracked": stepper.max_tracked,
                "max_trained": self.meta.max_trained_balls,
                "more_than_trained": stepper.max_tracked > self.meta.max_trained_balls,
                "state_slots": S.N_OBSTACLE_SLOTS,
            },
            "budget_ms": self.options.budget_ms,
            "latency_us": stepper.latency.summary(),
            "warmups": stepper.warmups,
            "waypoint": {"radius_px": self.options.waypoint_radius_px, "timeouts": stepper.waypoint.timeouts},
            "misses": {
                "hold_over_budget": stepper.holds["budget"],
                "hold_inference_failed": stepper.holds["inference"],
                "setpoint_after_budget": stepper.late,
            },
            "failsafes": {"stale_holds": stepper.holds["stale"], "stale_events": stepper.stale_events},
            "sanitised": dict(tel.sanitised),
            "motion": tel.motion_summary(),
            "world": {
                "component": self.world_component if v.known else None,
                "ignored_from_other_components": self.ignored_world_messages,
            },
            "link": link.stats.as_dict(),
            "signing": None if getattr(link, "verifier", None) is None else dict(link.verifier.stats.counts),
            "vehicle_events": [list(e) for e in v.events[-50:]],
            "vehicle_texts": v.texts[-20:],
            "path": stepper.path.rows,
            "tlog": None if tlog is None else tlog.path.name,
            "started_unix": round(self.started_wall, 3),
            "duration_s": round(time.time() - self.started_wall, 3),
        }
