"""How a run ends (:class:`RunEnd`): every outcome is decided here, and the end's HOLD is commanded here.

Outcomes: ``goal`` (the runtime's own check or the sim's "Goal reached"), ``max_steps``, ``interrupted``
(SIGINT/SIGTERM) — normal ends, the vehicle is left holding; ``collision`` and ``timeout`` (reported by the
sim), ``link_lost`` (no vehicle heartbeat), ``world_lost`` (no range sensors while positions come), ``error``
(a runtime error once engaged) — abnormal ends, HOLD unless ``--abnormal-end leave``; ``takeover`` (the vehicle
left GUIDED/OFFBOARD) and ``disarmed`` — the vehicle is handed back untouched. The first outcome recorded wins.
"""

from __future__ import annotations

from qnav.link import protocol
from qnav.link.protocol import EventKind, RoverMode
from qnav.runtime.options import HANDED_BACK_ENDS, NORMAL_ENDS, PX4_MAIN_AUTO, PX4_SUB_LOITER, RunOptions
from qnav.runtime.telemetry import Telemetry
from qnav.runtime.vehicle import Commander, VehicleState

#: After SIGINT/SIGTERM the end's HOLD is sent once and its ack waited for at most this long (s), so that the
#: process ends within a second even when nobody answers (docs/runtime.md, What a run does: Stop).
INTERRUPT_HOLD_WAIT_S = 0.5


class RunEnd:
    """The outcome of a run, what the vehicle reported that decides it, and the HOLD commanded at the end."""

    def __init__(self, options: RunOptions):
        self.options = options
        self.outcome: str | None = None
        self.detail = ""
        #: Reported by the vehicle while engaged: "Goal reached" (cleared by a new goal), the sim's collision or
        #: timeout events in order, a mode other than GUIDED/OFFBOARD, a disarm.
        self.goal_reported = False
        self.events: list[tuple[str, str]] = []
        self.left_mode = False
        self.disarmed = False
        #: The COMMAND_ACK result of the HOLD commanded at the end (None: none commanded or no answer).
        self.hold_result: int | None = None

    def record(self, outcome: str, detail: str = "") -> None:
        """End the run with ``outcome`` unless it has ended already."""
        if self.outcome is None:
            self.outcome, self.detail = outcome, detail

    # ------------------------------------------------------------------ what the vehicle says, engaged
    def on_heartbeat(self, vehicle: VehicleState) -> None:
        """The vehicle's HEARTBEAT once engaged: it left GUIDED/OFFBOARD, or it disarmed."""
        if not vehicle.in_offboard_mode():
            self.left_mode = True
        if not vehicle.armed:
            self.disarmed = True

    def on_event(self, kind: EventKind, detail: str, vehicle: VehicleState) -> None:
        """A qnav sim event (STATUSTEXT) once engaged."""
        if kind is EventKind.GOAL_REACHED:
            self.goal_reported = True
        elif kind is EventKind.COLLISION:
            self.events.append(("collision", detail))
        elif kind is EventKind.TIMEOUT:
            self.events.append(("timeout", detail))
        elif kind is EventKind.GOAL_CHANGED:
            self.goal_reported = False
        elif kind is EventKind.MODE and detail != RoverMode.GUIDED.name and not vehicle.is_px4:
            self.left_mode = True  # qnav sim says so before its next 1 Hz HEARTBEAT would

    def goal_moved(self) -> None:
        """A new goal: a "Goal reached" reported for the last one no longer ends the run."""
        self.goal_reported = False

    # ------------------------------------------------------------------ deciding
    def check(self, at_goal: bool, steps: int, vehicle: VehicleState) -> None:
        """After a batch of messages (and before a step): the goal, what the vehicle reported, max_steps."""
        if self.outcome is not None:
            return
        if at_goal:
            self.record("goal")
        elif self.goal_reported:
            self.record("goal", "reported by the vehicle")
        elif self.events:
            self.record(*self.events[0])
        elif self.left_mode:
            self.record(
                "takeover",
                f"vehicle left {'OFFBOARD' if vehicle.is_px4 else 'GUIDED'} for "
                f"{protocol.mode_name(vehicle.autopilot, vehicle.custom_mode)}",
            )
        elif self.disarmed:
            self.record("disarmed")
        elif self.options.max_steps is not None and steps >= self.options.max_steps:
            self.record("max_steps", f"{self.options.max_steps} steps")

    def check_timeouts(self, now: float, vehicle: VehicleState, telemetry: Telemetry) -> None:
        """From the timers: the vehicle's heartbeat gone (``link_lost``), or the world's range sensors gone while
        its positions still come (``world_lost``)."""
        opts = self.options
        if now - vehicle.heartbeat_wall > opts.heartbeat_timeout_s:
            self.record("link_lost", f"no vehicle heartbeat for {opts.heartbeat_timeout_s:g} s")
        elif (now - telemetry.position_wall <= opts.telemetry_timeout_s
              and now - telemetry.ranges_wall > opts.world_timeout_s):
            self.record("world_lost", f"no range sensors for {opts.world_timeout_s:g} s while the vehicle reports")

    # ------------------------------------------------------------------ stopping
    def should_hold(self) -> bool:
        """Whether this end commands HOLD: a normal end always, a handed-back one never, an abnormal one unless
        the options leave the vehicle as it is."""
        if self.outcome in NORMAL_ENDS:
            return True
        if self.outcome in HANDED_BACK_ENDS:
            return False
        return self.options.abnormal_end == "hold"

    def stop_vehicle(self, commands: Commander, vehicle: VehicleState) -> None:
        """At the end of an engaged run: leave the vehicle holding position (HOLD on ArduPilot, AUTO.LOITER on
        PX4) where :meth:`should_hold` says so. With the link lost it is said once, unwaited; when interrupted
        it is tried once with a short wait; else as any command. Another interrupt or a socket error meanwhile
        ends the attempt."""
        if not self.should_hold() or not vehicle.known:
            return
        mode = (PX4_MAIN_AUTO, PX4_SUB_LOITER) if vehicle.is_px4 else (int(RoverMode.HOLD), 0)
        try:
            if self.outcome == "link_lost":  # nobody may answer: say it once, do not wait
                commands.send_set_mode(*mode)
            elif self.outcome == "interrupted":  # someone wants the process to end: one try, a short wait
                wait = min(self.options.command_timeout_s, INTERRUPT_HOLD_WAIT_S)
                self.hold_result = commands.set_mode(*mode, timeout=wait, tries=1)
            else:
                self.hold_result = commands.set_mode(*mode)
        except (KeyboardInterrupt, OSError):
            pass
