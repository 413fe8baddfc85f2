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
class StepPlanner(_hotpath.StepCore):
    """The per-step hot path: telemetry values → state → Q-values → action → setpoint frame.

    ``runner`` is anything with a ``state`` (24,) float32 buffer, a ``q`` (8,) float32 output, both kept for
    its life, and ``run()`` (:class:`~qnav.runtime.policy.SingleStateRunner` in the runtime; the benchmarks
    plug torch and numpy runners into the same step). ``guard``: the loop guard (None: the first best action,
    like argmax); ``moves``: the 8 actions' (dx, dy) px; ``frame``: map px → NED; ``packer``: the link's
    setpoint layout, sequence and signing; ``budget_ns``: a step whose inference ends later than this after
    the telemetry arrived holds.

    The two per-step calls are compiled (``core/_hotpath.c``, StepCore), one call each:

    * ``plan(x, y, ranges, obstacles, goal_x, goal_y, rx_ns) -> (target_x, target_y, action)`` — the state
      into the runner's buffer (fill_state), ``runner.run()`` (any Exception is a hold, not a crash), the
      finite argmax (a NaN or ±inf Q-value is a hold), the budget check, the guard's choice from the Q-values
      and the state as float32 holds it (as in eval), the move. Action −1: hold at (x, y), :attr:`hold_reason`
      says why ("inference" or "budget"); :attr:`inference_ns` times run() and the argmax.
    * ``setpoint(time_ms, x, y, down) -> bytes | None`` — target px → NED (:meth:`ScalarFrame.to_ned`) and its
      SET_POSITION_TARGET_LOCAL_NED frame, byte for byte :meth:`~qnav.link.packers.SetpointPacker.pack`'s;
      None if it would not be finite. :attr:`last_ned` is the last frame's (north, east).

    Nothing is allocated per step but the returned tuple and frame; the only call back into Python is the
    runner's ``run()`` (and, on a signed link, the signature).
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
        # The guard's C chooser, bound once (LoopGuard.reset clears it in place).
        one = guard.one_episode() if guard is not None else None
        super().__init__(state=runner.state, q=runner.q, run=runner.run, clock=time.perf_counter_ns, guard=one,
                         moves=moves, budget_ns=budget_ns, ned=frame.ned_coefficients, **packer.wire())
        self.runner, self.guard = runner, guard  # the warm-up's; moves, frame and packer live in the core
        self._choose = one.choose if one is not None else None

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
        self.to_ned(x, y)

    def rewarm(self) -> None:
        """The network that runs at every step (a fallback's student) once more on the state of the last
        :meth:`warm`, nothing counted or kept: its weights back in the caches while the step waits."""
        runner = self.runner
        try:
            getattr(runner, "run_student", runner.run)()
        except Exception:  # the real step will find and count whatever is wrong
            return
