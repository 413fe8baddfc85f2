"""The per-report step of ``qnav run`` (:class:`Stepper`): on a new position, the planner's step (its hot path
is :class:`~qnav.runtime.step.StepPlanner`), the setpoint out, and what the run keeps of it; the hold setpoints,
the re-sends between steps, waypoint mode (:class:`Waypoint`) and the warm-up's timing (:class:`WarmPacing`)."""

from __future__ import annotations

import math
import time

from qnav.core import state as S
from qnav.link import protocol
from qnav.link.dialect import mavlink
from qnav.runtime.loop_guard import LoopGuard
from qnav.runtime.options import Progress, RunOptions
from qnav.runtime.step import StepPlanner
from qnav.runtime.steplog import StepLog
from qnav.runtime.telemetry import LatencyRecorder, Telemetry
from qnav.runtime.vehicle_guard import VehicleGuard

#: Telemetry periods (s) between which the step is warmed up before the next arrival (the live loop's
#: 10 Hz is in; a lockstep or burst rate, or a gap, is not).
WARM_MIN_PERIOD_S = 0.005
WARM_MAX_PERIOD_S = 1.0
#: The warm-up's period is the median of this many of the last intervals between positions.
WARM_INTERVALS = 5


class WarmPacing:
    """When the warm-up runs: the telemetry's period, the median of the last few intervals between positions
    (known before the first step and moved by no single late datagram), and the time the next warm-up is due,
    ``lead_ms`` before the next position."""

    def __init__(self, lead_ms: float):
        self.lead_ms = lead_ms
        #: Telemetry period (s; None: not measured) and when the warm-up is due (monotonic s).
        self.period_s: float | None = None
        self.warm_due = math.inf
        self._intervals: list[float] = []  # the last WARM_INTERVALS intervals between positions (s)
        self._last_arrival = -math.inf

    def time_position(self, arrived: float) -> None:
        """A new position arrived at ``arrived`` (monotonic s), engaged or not; a gap or a burst outside the
        warm-up's periods starts the measurement again."""
        dt = arrived - self._last_arrival
        self._last_arrival = arrived
        intervals = self._intervals
        if not WARM_MIN_PERIOD_S <= dt <= WARM_MAX_PERIOD_S:
            intervals.clear()
            self.period_s = None
            return
        intervals.append(dt)
        if len(intervals) > WARM_INTERVALS:
            del intervals[0]
        self.period_s = sorted(intervals)[len(intervals) // 2]  # the median (the upper one of an even count)

    def schedule(self, arrived: float, lockstep: bool) -> None:
        """After a step on telemetry that arrived at ``arrived`` (monotonic s): when to warm up for the next."""
        lead = self.lead_ms / 1000.0
        self.warm_due = math.inf
        if lead <= 0.0 or lockstep or self.period_s is None:
            return
        if self.period_s > 4.0 * lead:  # at a faster rate the caches are still warm from the last step
            self.warm_due = arrived + self.period_s - lead


class Waypoint:
    """Waypoint mode (``radius_px`` > 0): the last step's target, where its move started and when it was sent;
    a new position gets a step once the vehicle is within the radius of the target or as far along its move,
    or once the target is ``timeout_s`` old."""

    def __init__(self, radius_px: float, timeout_s: float):
        self.radius_px, self.timeout_s = radius_px, timeout_s
        #: The last step's target (None: none, or the step held) and the position it was planned from.
        self.target: tuple[float, float] | None = None
        self.origin = (0.0, 0.0)
        self.sent_wall = -math.inf
        #: Steps that came from the timeout.
        self.timeouts = 0

    def due(self, x: float, y: float) -> bool:
        """Whether the vehicle at (x, y) px gets the next step (always when the mode is off or after a hold)."""
        radius, target = self.radius_px, self.target
        if radius <= 0.0 or target is None:
            return True
        if math.hypot(x - target[0], y - target[1]) <= radius:
            return True
        # ... or it has come as far along the move as that, beside the target (a car that cannot turn onto
        # it would otherwise circle it): past the line across the move R before the target
        (fx, fy), (tx, ty) = self.origin, target
        length = math.hypot(tx - fx, ty - fy)
        if length > 0.0 and ((x - fx) * (tx - fx) + (y - fy) * (ty - fy)) / length >= length - radius:
            return True
        if time.monotonic() - self.sent_wall >= self.timeout_s:
            self.timeouts += 1
            return True
        return False


class Stepper:
    """One planner step per new position of the vehicle, and everything a step leaves: the setpoint (and its
    re-sends), the counts of holds and late setpoints, the latencies, the path (``path``, a
    :class:`~qnav.runtime.steplog.StepLog`) and the progress callback.

    ``telemetry`` holds the step's input; ``link`` takes the setpoint frames; ``runner``, ``guard`` and
    ``moves`` make the :class:`~qnav.runtime.step.StepPlanner` once :meth:`bind` names the vehicle;
    ``max_trained`` is how many obstacles the model was trained with (a notice when a step sees more).
    ``lockstep``: one setpoint per step — no re-sends, no warm-up, no waypoint mode."""

    def __init__(self, telemetry: Telemetry, link, options: RunOptions, runner, guard: LoopGuard | None,
                 moves: list[list[float]], max_trained: int, path: StepLog, vehicle_guard: VehicleGuard | None = None):
        self.telemetry, self.link, self.options = telemetry, link, options
        self.runner, self.guard, self.moves = runner, guard, moves
        #: The vehicle guard (None: off) and the steps it moved the network's carrot.
        self.vehicle_guard = vehicle_guard
        self.guard_overrides = 0
        self.max_trained = max_trained
        self.path = path
        self.lockstep = bool(options.lockstep) if options.lockstep is not None else False
        self.budget_ns = int(options.budget_ms * 1e6)
        self.planner: StepPlanner | None = None
        self.packer = None
        self.steps = 0
        self.holds = {"budget": 0, "inference": 0, "stale": 0}
        self.late = 0
        self.latency = LatencyRecorder()
        #: The most obstacle tracks any step's state was built from.
        self.max_tracked = 0
        #: The time_boot_ms of the position the last step planned on (a position gets one step at most).
        self.stepped_ms = -1
        #: The last setpoint sent, (time_boot_ms, north, east, down), and when (monotonic s): the re-sends'.
        self.last_setpoint: tuple[int, float, float, float] | None = None
        self.last_send = -math.inf
        #: Holding on stale telemetry (until the next step), and each time it began.
        self.holding_stale = False
        self.stale_events: list[dict] = []
        self.waypoint = Waypoint(options.waypoint_radius_px, options.waypoint_timeout_s)
        self.pacing = WarmPacing(options.warm_lead_ms)
        self.warmups = 0

    def bind(self, system_id: int, component_id: int) -> None:
        """The setpoints' target (the vehicle, once its heartbeat named it): the packer and the planner."""
        from qnav.link.packers import SetpointPacker

        self.packer = SetpointPacker(
            self.link.encoder, system_id, component_id, mavlink.MAV_FRAME_LOCAL_NED, protocol.SETPOINT_TYPE_MASK
        )
        self.planner = StepPlanner(self.runner, self.guard, self.moves, self.telemetry.fast, self.packer,
                                   self.budget_ns)

    def due(self) -> bool:
        """Whether the current position gets a step: always but in waypoint mode (never in lockstep)."""
        tel = self.telemetry
        return self.lockstep or self.waypoint.due(tel.x, tel.y)

    def step(self, goal: tuple[float, float], rx_ns: int, decoded_ns: int) -> None:
        """One planner step on the current telemetry (``rx_ns``: when its datagram was read, ``decoded_ns``:
        when its position was decoded) and its bookkeeping; stale range sensors get a hold."""
        tel = self.telemetry
        x, y = tel.x, tel.y
        t_ms = tel.time_ms
        self.stepped_ms = t_ms
        planner = self.planner
        if tel.sensors_fresh(self.options.telemetry_timeout_s * 1000.0):
            obstacles = tel.obstacles()
            if len(obstacles) > self.max_tracked:
                self._more_tracked(len(obstacles))
            tx, ty, action = planner.plan(x, y, tel.ranges, obstacles, goal[0], goal[1], rx_ns)
            if action < 0:
                self.holds[planner.hold_reason] += 1
            elif self.vehicle_guard is not None:
                tx, ty = self._guard_carrot(x, y)
        else:
            tx, ty, action = x, y, -1
            planner.inference_ns = 0
            self.holds["stale"] += 1
        frame = planner.setpoint(t_ms, tx, ty, tel.down)
        if frame is not None:
            self.link.write(frame)
            self.last_setpoint = (t_ms, *planner.last_ned, tel.down)
            self.last_send = time.monotonic()
        t_out = time.perf_counter_ns()
        self.holding_stale = False
        self.steps += 1
        wp = self.waypoint
        wp.target = (tx, ty) if action >= 0 else None
        wp.origin = (x, y)
        wp.sent_wall = time.monotonic()
        self.pacing.schedule(tel.position_wall, self.lockstep)
        step_ns = t_out - rx_ns
        if step_ns > self.budget_ns:
            self.late += 1
        self.latency.record(step_ns, t_out - decoded_ns, planner.inference_ns)
        if frame is not None:
            self.link.log(frame)
        self.path.append([self.steps, t_ms, round(x, 4), round(y, 4), action])
        if self.options.progress is not None:
            dist = math.hypot(x - goal[0], y - goal[1])
            self.options.progress(Progress(self.steps, t_ms, (x, y), goal, dist, action, step_ns / 1000.0,
                                           (t_out - decoded_ns) / 1000.0, planner.inference_ns / 1000.0))

    def _guard_carrot(self, x: float, y: float) -> tuple[float, float]:
        """The vehicle guard's carrot for the vehicle at (x, y) px as its telemetry last told its motion."""
        tel, runner = self.telemetry, self.runner
        vx, vy = tel.velocity_px
        tx, ty, index = self.vehicle_guard.choose_one(runner.q, runner.state, x, y, tel.heading_psi,
                                                      math.hypot(vx, vy), tel.yaw_rate)
        self.guard_overrides += index != 0
        return tx, ty

    def _more_tracked(self, n: int) -> None:
        """A step saw ``n`` tracks, more than any before: the notice, once, when it exceeds training's."""
        trained = self.max_trained
        if self.max_tracked <= trained < n and self.options.notice is not None:
            self.options.notice(obstacle_notice(n, trained))
        self.max_tracked = n

    def send_hold(self) -> None:
        """A hold setpoint: the vehicle's last confirmed position (sent and logged; never a non-finite one)."""
        tel = self.telemetry
        down = tel.down
        frame = self.planner.setpoint(tel.time_ms, tel.x, tel.y, down)
        if frame is None:
            return
        self.link.write(frame)
        self.last_setpoint = (tel.time_ms, *self.planner.last_ned, down)
        self.last_send = time.monotonic()
        self.link.log(frame)

    def hold_stale(self, age_s: float) -> None:
        """The telemetry is ``age_s`` old, past its timeout: hold where the vehicle was last seen (counted, once
        until the next step)."""
        tel = self.telemetry
        self.holding_stale = True
        self.waypoint.target = None  # the vehicle holds where it is: the next position gets a step
        self.holds["stale"] += 1
        self.stale_events.append(
            {"step": self.steps, "age_s": round(age_s, 4), "hold_px": [round(tel.x, 4), round(tel.y, 4)]}
        )
        self.send_hold()

    def resends(self) -> bool:
        """Whether the current setpoint is re-sent between steps (``resend_hz``, never in lockstep)."""
        return self.options.resend_hz > 0 and not self.lockstep and self.last_setpoint is not None

    def resend_due(self) -> float:
        """When the next re-send is due (monotonic s; only where :meth:`resends`)."""
        return self.last_send + 1.0 / self.options.resend_hz

    def resend(self, now: float) -> None:
        """The current setpoint again, where :meth:`resends` and its time has come."""
        if self.resends() and now - self.last_send >= 1.0 / self.options.resend_hz:
            t, north, east, down = self.last_setpoint
            frame = self.packer.pack(t, north, east, down)
            self.link.write(frame)
            self.link.log(frame)
            self.last_send = now

    def warm(self, goal: tuple[float, float] | None) -> None:
        """The step once on the last telemetry, without effect, just before the next is due (None: no goal,
        or the run has ended: none)."""
        self.pacing.warm_due = math.inf
        if self.planner is None or goal is None:
            return
        tel = self.telemetry
        self.link.warm()
        self.planner.warm(tel.x, tel.y, tel.ranges, tel.obstacles(), goal[0], goal[1])
        self.warmups += 1

    def rewarm(self) -> None:
        """The student network once more without effect (its weights back in the caches while the step waits)."""
        self.planner.rewarm()


def obstacle_notice(tracked: int, trained: int) -> str:
    """The one line a run prints when the world holds more obstacles than the model was trained with."""
    slots = S.N_OBSTACLE_SLOTS
    beyond = f"; the nearest {slots} fill the state" if tracked > slots else ""
    return (f"note: {tracked} obstacles tracked, the model was trained with at most {trained}{beyond} "
            "(input it never saw in training)")
