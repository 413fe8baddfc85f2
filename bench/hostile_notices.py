"""The STATUSTEXT notices a target sent during ``qnav bench hostile``'s fuzz, as its genuine peer received them.

Each received STATUSTEXT is classified by its text alone (not by the sender's own labels): a refusal's notice of
the sim (``Rejected: …``, one kind per row of docs/sim.md, Notices), one of the runtime's (``qnav: …``,
docs/runtime.md, Bounds), or an event of the sim's own (``Armed``, ``Mode: GUIDED``, ``Collision: …``: state
changes of the genuine drive, reported once each, not notices). Per notice kind: the count, and the most
notices of the kind in any 1-second window of their receive times (a sliding window, half-open as the limiter's
interval is: two notices exactly 1 s apart are in no window together), per target instance — a sim, one run —
since each has its own limit. The pass criterion: at most one per kind in every window.
"""

from __future__ import annotations

import itertools
import re
import socket
import struct

from qnav.link.protocol import EventKind, parse_event

#: Linux's SO_TIMESTAMPNS (and SCM_TIMESTAMPNS): the kernel's receive time of each datagram (CLOCK_REALTIME).
SO_TIMESTAMPNS = 35
#: The window of the criterion (s).
WINDOW_S = 1.0
#: The refusal notices of the sim by the first word of their detail (the rest is the peer's values).
_FIRST_WORD_KINDS = {"mode": "mode", "reposition": "reposition", "arm": "arm", "message": "message interval",
                     "reboot": "reboot"}
_NUMBER = re.compile(r"0x[0-9A-Fa-f]+|-?\d+(\.\d+)?")


def notice_kind(text: str | bytes) -> tuple[str, bool]:
    """(kind, whether it is a notice) of a received STATUSTEXT's text: ``("setpoint: frame # unsupported",
    True)``, ``("goal outside the map", True)``, ``("event: ARMED", False)``."""
    if isinstance(text, bytes | bytearray):
        text = bytes(text).decode(errors="replace")
    text = text.rstrip("\x00")
    if text.startswith("qnav: "):  # the runtime's
        body = text[len("qnav: "):]
        for kind in ("goal outside the map", "new goal", "telemetry stale"):
            if body.startswith(kind):
                return kind, True
        return "qnav: " + _NUMBER.sub("#", body), True
    event = parse_event(text)
    if event is None:
        return "other: " + _NUMBER.sub("#", text), True
    kind, detail = event
    if kind is not EventKind.REJECTED:
        return f"event: {kind.name}", False
    return _refusal_kind(detail), True


def _refusal_kind(detail: str) -> str:
    """The kind of a sim's ``Rejected: DETAIL`` (docs/sim.md, Notices), the peer's values left out."""
    if detail.startswith("setpoint ignored: "):
        return detail
    if detail.startswith("setpoint: "):  # one kind per problem: its first clause's first words, numbers as #
        problem = re.split(r"[,:]", _NUMBER.sub("#", detail[len("setpoint: "):]), maxsplit=1)[0]
        return "setpoint: " + " ".join(problem.split()[:4])
    words = detail.split()
    if words and words[0] == "param":
        if len(words) >= 2 and words[-1] == "unknown":
            return "param unknown"
        return f"param {words[1].rstrip(':') if len(words) > 1 else '?'} refused"
    return _FIRST_WORD_KINDS.get(words[0].rstrip(":") if words else "", "command")


def max_in_window(times: list[float], window: float = WINDOW_S) -> int:
    """The most of ``times`` in any half-open window ``[t, t + window)`` (0 for none)."""
    ts = sorted(times)
    best, lo = 0, 0
    for hi, t in enumerate(ts):
        while t - ts[lo] >= window:
            lo += 1
        best = max(best, hi - lo + 1)
    return best


class NoticeCount:
    """The notices of one fuzz, per kind: counts, and the busiest window of each target instance."""

    def __init__(self) -> None:
        self.count: dict[str, int] = {}
        self.max_per_window: dict[str, int] = {}
        self.min_gap_s: dict[str, float] = {}
        self.events: dict[str, int] = {}

    def add_instance(self, received: list[tuple[float, str | bytes]]) -> None:
        """The STATUSTEXTs one sim or one run sent, as (receive time s, text)."""
        times: dict[str, list[float]] = {}
        for t, text in received:
            kind, is_notice = notice_kind(text)
            if not is_notice:
                self.events[kind] = self.events.get(kind, 0) + 1
                continue
            times.setdefault(kind, []).append(t)
        for kind, ts in times.items():
            self.count[kind] = self.count.get(kind, 0) + len(ts)
            self.max_per_window[kind] = max(self.max_per_window.get(kind, 0), max_in_window(ts))
            ts.sort()
            gaps = [b - a for a, b in itertools.pairwise(ts)]
            if gaps:
                self.min_gap_s[kind] = round(min(self.min_gap_s.get(kind, float("inf")), min(gaps)), 4)

    def report(self) -> dict:
        """The JSON of the bench: per kind count, max in a 1 s window, smallest gap; the pass criterion."""
        kinds = {k: {"count": n, "max_per_1s": self.max_per_window[k], "min_gap_s": self.min_gap_s.get(k)}
                 for k, n in sorted(self.count.items())}
        return {"clock": "receive times (wall), a sliding 1 s window per target instance", "kinds": kinds,
                "total": sum(self.count.values()), "events": dict(sorted(self.events.items())),
                "max_per_kind_per_1s": max(self.max_per_window.values(), default=0),
                "at_most_one_per_kind_per_second": all(n <= 1 for n in self.max_per_window.values())}


def receive_times(sock: socket.socket) -> None:
    """Have the kernel stamp each datagram ``sock`` receives (read them with :func:`recv_stamped`)."""
    sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)


def recv_stamped(sock: socket.socket, size: int = 65536) -> tuple[bytes, float | None]:
    """One datagram and the kernel's receive time (UNIX s; None when the kernel gave none)."""
    data, ancillary, _flags, _addr = sock.recvmsg(size, 64)
    for level, kind, payload in ancillary:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(payload) >= 16:
            sec, nsec = struct.unpack("qq", payload[:16])
            return data, sec + nsec * 1e-9
    return data, None
