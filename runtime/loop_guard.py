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
from qnav.runtime import state as S

DEFAULT_HORIZON = 8
DEFAULT_RADIUS = 10.0


class LoopGuard:
    """Tabu memory for N parallel episodes."""

    def __init__(self, n: int, actions: np.ndarray, b_px: float, horizon: int = DEFAULT_HORIZON,
                 radius: float = DEFAULT_RADIUS):
        self.n, self.horizon, self.radius2 = n, horizon, radius * radius
        self.moves = b_px * np.asarray(actions, dtype=np.float64)  # (8, 2)
        self._move_list = self.moves.tolist()  # for choose_one
        self.history = np.full((n, horizon, 2), np.nan)
        self.head = 0
        self._mirror: list[tuple[float, float] | None] = []  # choose_one's copy of history[0] (None: empty)
        self._mirror_head = -1  # the head the mirror was made at (−1: rebuild)

    def reset(self, envs: np.ndarray | None = None) -> None:
        """Forget the history of the given envs (all by default): a new episode starts there."""
        if envs is None:
            self.history[:] = np.nan
        else:
            self.history[envs] = np.nan
        self._mirror_head = -1

    def choose(self, q: np.ndarray, positions: np.ndarray) -> np.ndarray:
        """Actions (N,) from Q-values (N, 8) and current positions (N, 2); records the positions."""
        pos = np.asarray(positions, dtype=np.float64)
        cand = pos[:, None, :] + self.moves[None]  # (N, 8, 2)
        diff = cand[:, :, None, :] - self.history[:, None, :, :]  # (N, 8, K, 2)
        with np.errstate(invalid="ignore"):
            tabu = (np.sum(diff * diff, axis=-1) < self.radius2).any(axis=-1)  # NaN history → False
        masked = np.where(tabu, -np.inf, q)
        choice = np.argmax(masked, axis=1)
        all_tabu = tabu.all(axis=1)
        choice[all_tabu] = np.argmax(q[all_tabu], axis=1)
        self.history[:, self.head % self.horizon] = pos
        self.head += 1
        return choice

    def choose_one(self, q: list[float], x: float, y: float) -> int:
        """:meth:`choose` for a guard of one episode (n = 1) without numpy temporaries: the runtime's step.

        ``q`` holds the 8 finite Q-values, (x, y) is the position. Same action and the same history
        update as ``choose(q[None], [[x, y]])`` (a test proves it): actions are tried best Q first (ties
        by index, like argmax), the first whose nominal next position is not tabu wins, all tabu → the
        plain argmax; distances in the same float64 arithmetic as the vectorised version. The history is
        mirrored slot by slot in a Python list (rebuilt from :attr:`history` whenever :meth:`choose` or
        :meth:`reset` ran in between), so the step reads no numpy array.
        """
        if self.n != 1:
            raise ValueError("choose_one needs a guard of one episode (n = 1)")
        if self._mirror_head != self.head:
            self._mirror = [(hx, hy) if hx == hx else None for hx, hy in self.history[0].tolist()]  # NaN: empty
            self._mirror_head = self.head
        history = [p for p in self._mirror if p is not None]
        best = q.index(max(q))  # the first of equal maxima, like argmax
        choice = best
        if history and self._tabu(best, x, y, history):
            for a in sorted(range(len(q)), key=q.__getitem__, reverse=True)[1:]:  # stable on ties
                if not self._tabu(a, x, y, history):
                    choice = a
                    break
        k = self.head % self.horizon
        slots = self.history[0]
        slots[k, 0] = x
        slots[k, 1] = y
        self._mirror[k] = (x, y)
        self.head += 1
        self._mirror_head = self.head
        return choice

    def _tabu(self, action: int, x: float, y: float, history: list[tuple[float, float]]) -> bool:
        mx, my = self._move_list[action]
        cx, cy = x + mx, y + my
        r2 = self.radius2
        for hx, hy in history:
            dx, dy = cx - hx, cy - hy
            if dx * dx + dy * dy < r2:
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
