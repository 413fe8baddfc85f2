"""The hot path of one runtime step: state, inference, loop guard, setpoint frame (:class:`StepPlanner`)."""

from __future__ import annotations

import os
import time

os.environ.setdefault("MAVLINK20", "1")

from qnav.core import state as S
from qnav.core.state import _hotpath
from qnav.runtime.loop_guard import LoopGuard
from qnav.runtime.telemetry import ScalarFrame

finite_argmax = _hotpath.finite_argmax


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
        # The guard's C chooser, bound once (LoopGuard.reset clears it in place); no guard: the first best.
        self._choose = guard.one_episode().choose if guard is not None else None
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
            action = finite_argmax(runner.q)  # −1 if any value is NaN or ±inf
        except Exception:  # any failure of the session is a hold, not a crash
            action = -1
        t1 = time.perf_counter_ns()
        self.inference_ns = t1 - t0
        if action < 0:
            self.hold_reason = "inference"
            return x, y, -1
        if t1 - rx_ns > self.budget_ns:
            self.hold_reason = "budget"
            return x, y, -1
        # The guard reads the state as float32 holds it, as in eval; without one, the first best, like argmax.
        choose = self._choose
        if choose is not None:
            action = choose(runner.q, runner.state)
        mx, my = self.moves[action]
        return x + mx, y + my, action

    def warm(self, x: float, y: float, ranges: list[float], obstacles: list[tuple[float, float]],
             goal_x: float, goal_y: float) -> None:
        """:meth:`plan` on the last telemetry with no effect (the guard remembers nothing, nothing is sent):
        run just before the next telemetry is due, it brings the step's weights and code back into the
        caches, which 100 ms of waiting at 10 Hz has emptied (docs/runtime.md, "Benchmarks")."""
        runner = self.runner
        S.fill_state(runner.state, x, y, ranges, obstacles, goal_x, goal_y)
        try:
            getattr(runner, "run_both", runner.run)()  # a model with a fallback: both networks warm
            if self._choose is not None and finite_argmax(runner.q) >= 0:
                self._choose(runner.q, runner.state, commit=False)
        except Exception:  # the real step will find and count whatever is wrong
            return
        self.frame.to_ned(x, y)

    def rewarm(self) -> None:
        """The network that runs at every step (a fallback's student) once more on the state of the last
        :meth:`warm`, nothing counted or kept: its weights back in the caches while the step waits."""
        runner = self.runner
        try:
            getattr(runner, "run_student", runner.run)()
        except Exception:  # the real step will find and count whatever is wrong
            return

    def setpoint(self, time_ms: int, x: float, y: float, down: float) -> bytes | None:
        """The SET_POSITION_TARGET_LOCAL_NED frame of target (x, y) px; None if it would not be finite."""
        north, east = self.frame.to_ned(x, y)
        if not (north - north == 0.0 and east - east == 0.0):
            return None
        self.last_ned = (north, east)
        return self.packer.pack(time_ms, north, east, down)
