"""Loop guard: the greedy action, unless it leads back to where the robot just was.

A deterministic greedy Q-policy in a deterministic world can fall into a cycle (the paper reports the
same, §6.5): the failures of a well-trained model are cycles that run into the step limit, not
collisions. The guard keeps the last ``horizon`` positions of each episode and picks the best-Q action
whose nominal next position ``q + B·a`` is more than ``radius`` px from all of them; when every action is
tabu it falls back to the plain argmax. It is part of the deployed planner: `qnav eval`, the SITL
experiments and `qnav run` all use it (no train/serve skew), and `--no-loop-guard` turns it off.
"""

from __future__ import annotations

import numpy as np
from qnav.core import state as S

DEFAULT_HORIZON = 8
DEFAULT_RADIUS = 10.0


class LoopGuard:
    """Tabu memory for N parallel episodes."""

    def __init__(self, n: int, actions: np.ndarray, b_px: float, horizon: int = DEFAULT_HORIZON,
                 radius: float = DEFAULT_RADIUS):
        self.n, self.horizon, self.radius2 = n, horizon, radius * radius
        self.moves = b_px * np.asarray(actions, dtype=np.float64)  # (8, 2)
        self._move_list = self.moves.tolist()  # for choose_one
        self._history = np.full((n, horizon, 2), np.nan)
        self.head = 0
        # choose_one's copy of history[0] as (x, y) floats, NaN for an empty slot. Exactly one of the two
        # copies may be ahead of the other: the list after choose_one (written back on the next read of
        # `history`), the array after choose / reset (the list is then rebuilt).
        self._mirror: list[tuple[float, float]] = []
        self._mirror_valid = False
        self._array_stale = False

    @property
    def history(self) -> np.ndarray:
        """The last ``horizon`` positions of each episode (N, horizon, 2), NaN where none yet."""
        if self._array_stale:
            self._history[0] = self._mirror
            self._array_stale = False
        return self._history

    def reset(self, envs: np.ndarray | None = None) -> None:
        """Forget the history of the given envs (all by default): a new episode starts there."""
        history = self.history
        if envs is None:
            history[:] = np.nan
        else:
            history[envs] = np.nan
        self._mirror_valid = False

    def choose(self, q: np.ndarray, positions: np.ndarray) -> np.ndarray:
        """Actions (N,) from Q-values (N, 8) and current positions (N, 2); records the positions."""
        pos = np.asarray(positions, dtype=np.float64)
        history = self.history
        cand = pos[:, None, :] + self.moves[None]  # (N, 8, 2)
        diff = cand[:, :, None, :] - history[:, None, :, :]  # (N, 8, K, 2)
        with np.errstate(invalid="ignore"):
            tabu = (np.sum(diff * diff, axis=-1) < self.radius2).any(axis=-1)  # NaN history → False
        masked = np.where(tabu, -np.inf, q)
        choice = np.argmax(masked, axis=1)
        all_tabu = tabu.all(axis=1)
        choice[all_tabu] = np.argmax(q[all_tabu], axis=1)
        history[:, self.head % self.horizon] = pos
        self.head += 1
        self._mirror_valid = False
        return choice

    def choose_one(self, q: list[float], x: float, y: float) -> int:
        """:meth:`choose` for a guard of one episode (n = 1) without numpy: the runtime's step.

        ``q`` holds the 8 finite Q-values, (x, y) is the position. Same action and the same history
        update as ``choose(q[None], [[x, y]])`` (a test proves it): actions are tried best Q first (ties
        by index, like argmax), the first whose nominal next position is not tabu wins, all tabu → the
        plain argmax; distances in the same float64 arithmetic as the vectorised version, an empty (NaN)
        slot never tabu, as there. The history lives in a Python list while only this method runs; the
        array :attr:`history` is brought up to date when something reads it.
        """
        if self.n != 1:
            raise ValueError("choose_one needs a guard of one episode (n = 1)")
        if not self._mirror_valid:
            self._mirror = [(hx, hy) for hx, hy in self._history[0].tolist()]
            self._mirror_valid = True
        history = self._mirror
        best = q.index(max(q))  # the first of equal maxima, like argmax
        choice = best
        if self._tabu(best, x, y, history):
            for a in sorted(range(len(q)), key=q.__getitem__, reverse=True)[1:]:  # stable on ties
                if not self._tabu(a, x, y, history):
                    choice = a
                    break
        history[self.head % self.horizon] = (x, y)
        self.head += 1
        self._array_stale = True
        return choice

    def _tabu(self, action: int, x: float, y: float, history: list[tuple[float, float]]) -> bool:
        mx, my = self._move_list[action]
        cx, cy = x + mx, y + my
        r2 = self.radius2
        for hx, hy in history:
            dx, dy = cx - hx, cy - hy
            if dx * dx + dy * dy < r2:  # False for an empty (NaN) slot
                return True
        return False


class GuardedPolicy:
    """``act(states)`` of a Q-policy with a :class:`LoopGuard`; call :meth:`reset` at episode starts."""

    def __init__(self, policy, n: int, actions: np.ndarray, b_px: float, **guard_options):
        self.policy = policy
        self.guard = LoopGuard(n, actions, b_px, **guard_options)

    def reset(self, envs: np.ndarray | None = None) -> None:
        self.guard.reset(envs)

    def act(self, states: np.ndarray) -> np.ndarray:
        q = self.policy.q_values(states)
        return self.guard.choose(q, np.asarray(states)[:, S.ROBOT])

    __call__ = act
