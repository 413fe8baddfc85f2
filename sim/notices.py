"""Rejection notices: the ``STATUSTEXT "Rejected: …"`` a sim component sends when it refuses something.

Every refusal a peer can provoke goes through one :class:`~qnav.link.notices.NoticeLimiter` (the runtime's
notices go through another): at most one notice per *kind* and :data:`NOTICE_INTERVAL_S`, whatever the refused
values were, so a peer can neither raise the notice rate by varying them nor grow the limiter's table
(docs/sim.md, Notices, lists the kinds). The refusal itself — the COMMAND_ACK, the unchanged PARAM_VALUE, the
counters — is never limited; only the text is. What a notice echoes of the peer's values is bounded: numbers
to what their MAVLink field can carry, names to printable ASCII of a parameter id's length.
"""

from __future__ import annotations

from qnav.link.notices import NOTICE_INTERVAL_S, NoticeLimiter

__all__ = ["MAX_ECHOED_NAME", "NOTICE_INTERVAL_S", "NoticeLimiter", "notice_kind", "printable"]

#: The kind of a refusal's notice by the first word of its detail text (texts that qnav writes itself).
_KIND_BY_FIRST_WORD = {
    "mode": "mode",
    "reposition": "reposition",
    "arm": "arm",
    "message": "message interval",
    "reboot": "reboot",
}
#: The longest name a notice echoes: a PARAM id's 16 characters.
MAX_ECHOED_NAME = 16


def notice_kind(detail: str) -> str:
    """The rate-limit kind of a command's refusal detail (``"mode 12 unsupported"`` → ``"mode"``)."""
    first = detail.split(" ", 1)[0].rstrip(":")
    return _KIND_BY_FIRST_WORD.get(first, "command")


def printable(name: str, limit: int = MAX_ECHOED_NAME) -> str:
    """A peer's name as a notice may echo it: printable ASCII only (others become ``?``), at most ``limit``."""
    return "".join(c if c.isascii() and c.isprintable() else "?" for c in name[:limit])
