"""The rate limit of the ``STATUSTEXT`` notices that ``qnav sim`` and ``qnav run`` send when they refuse
something a peer sent: at most one notice per *kind* and :data:`NOTICE_INTERVAL_S`.

A kind is a fixed label (``"mode"``, ``"setpoint: frame # unsupported"``, ``"goal outside the map"``), never a
text carrying a peer's values, so a peer can neither raise the notice rate by varying them nor grow the
limiter's table. The interval runs from when the notice went out (:meth:`NoticeLimiter.settle`, called after
the send), so a send that was late — the thread preempted between the decision and the socket — cannot bring
the next notice of its kind closer than the interval on the wire. The refusal itself (an ack, a reply, a
counter) is never limited; only the text is. The sim's kinds: :mod:`qnav.sim.notices` and docs/sim.md,
Notices; the runtime's: docs/runtime.md, Bounds.
"""

from __future__ import annotations

import time
from collections.abc import Callable

#: Repeated notices of one kind are sent at most this often (seconds of the limiter's clock: wall seconds).
NOTICE_INTERVAL_S = 1.0


class NoticeLimiter:
    """One notice per kind and ``interval_s`` of ``clock`` (the kinds are a fixed few labels, so the table stays
    small)."""

    def __init__(self, interval_s: float = NOTICE_INTERVAL_S, clock: Callable[[], float] = time.monotonic):
        self.interval_s = interval_s
        self._clock = clock
        self._last: dict[str, float] = {}
        self._granted: list[str] = []  # kinds let through since the last settle
        #: Notices not sent because their kind had one within the interval.
        self.suppressed = 0
        #: Notices let through, per kind.
        self.sent: dict[str, int] = {}

    def due(self, kind: str) -> bool:
        """Whether a notice of ``kind`` may go out now (and, if so, that it goes: the caller sends it, then
        calls :meth:`settle`)."""
        now = self._clock()
        last = self._last.get(kind)
        if last is not None and now - last < self.interval_s:
            self.suppressed += 1
            return False
        self._last[kind] = now
        self._granted.append(kind)
        self.sent[kind] = self.sent.get(kind, 0) + 1
        return True

    def settle(self) -> None:
        """The notices let through since the last call are out: their interval runs from now."""
        if self._granted:
            now = self._clock()
            for kind in self._granted:
                self._last[kind] = now
            self._granted.clear()
