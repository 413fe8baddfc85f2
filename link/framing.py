"""Frames out of untrusted bytes: the one scanner every qnav MAVLink endpoint reads with, and its counters.

A candidate frame starts at a magic byte (``FD`` MAVLink 2, ``FE`` MAVLink 1) and is as long as its header
says (:func:`qnav.link.mavwire.frame_length`). Before anything is decoded its X.25 CRC (with the message's
CRC_EXTRA) is checked in C; a candidate that fails, or that pymavlink then refuses, is not a frame, and the
scan resumes at the next magic byte after its first byte — never by decoding again at every offset — so a
datagram costs time linear in its length whatever it holds. A candidate of a message id outside the dialect has
no CRC_EXTRA to check it with: it is counted (``unknown_ids``) and scanned past like a bad one, so that no
unverifiable header can swallow the good frame behind it. With a ``wanted`` set, a frame whose id is not in
it but whose CRC is good is counted as ``skipped`` and never decoded. With ``fast_decode`` the runtime's
per-step messages are decoded from the bytes (:mod:`qnav.link.fastdecode`), the rest by pymavlink. With a
:class:`~qnav.link.signing.SignatureVerifier` a frame is delivered only if its signature is accepted; it is
logged (``.tlog``) before that check, as received.

:class:`LinkStats` counts, per link:

* ``datagrams`` reads (UDP datagrams or TCP chunks), ``bytes_in`` their bytes;
* ``frames_in`` frames delivered (decoded, signature accepted), ``skipped`` good frames not wanted;
* ``junk_bytes`` bytes that were no part of a good frame, ``bad_frames`` candidates that failed their CRC or
  decode, ``truncated`` datagrams that ended inside a frame, ``oversize`` stream buffers dropped for
  holding more than any frame needs, ``unknown_ids`` frames of ids outside the dialect,
  ``rejected_signing`` frames the verifier refused;
* ``frames_out`` frames sent, ``send_errors`` failed sends.
"""

from __future__ import annotations

import os
from binascii import crc_hqx
from collections.abc import Callable
from dataclasses import dataclass

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import ardupilotmega as mavlink
from qnav.link import signing
from qnav.link.fastdecode import FAST_TYPES, decode_fast
from qnav.link.mavwire import (
    CHECKSUM_LEN,
    IFLAG_SIGNED,
    MAGIC_V1,
    MAGIC_V2,
    REVERSE_BITS,
    SIGNATURE_LEN,
    frame_length,
    next_magic,
)
from qnav.link.tlog import TlogWriter

#: A stream buffer never needs more than this to hold one frame (a frame is at most 280 bytes); a peer that
#: leaves more undecodable bytes pending has them dropped (counted as ``oversize`` and junk).
MAX_PENDING = 4096
#: Candidate frames (magic bytes) that may fail in one datagram or read before the rest of it is dropped as
#: junk (counted ``abandoned``): a sender's datagram holds whole frames, so only garbage fails at all, and
#: this caps what garbage can cost — a 64 KB datagram of ``FE 00`` is 32 753 candidates, ≈ 0.1 s of checks.
MAX_FAILED_CANDIDATES = 64

_MAGICS = frozenset({MAGIC_V1, MAGIC_V2})
#: Each message id's CRC_EXTRA byte, bit-reflected (it follows the reflected frame into the CRC).
_CRC_EXTRA_REFLECTED = {msgid: bytes((REVERSE_BITS[info.crc_extra],)) for msgid, info in mavlink.mavlink_map.items()}


@dataclass
class LinkStats:
    """Receive and send counters of one link (the run and episode summaries carry them)."""

    datagrams: int = 0
    bytes_in: int = 0
    frames_in: int = 0
    skipped: int = 0
    junk_bytes: int = 0
    bad_frames: int = 0
    truncated: int = 0
    oversize: int = 0
    unknown_ids: int = 0
    rejected_signing: int = 0
    frames_out: int = 0
    send_errors: int = 0
    #: Datagrams (or stream reads) whose rest was dropped after MAX_FAILED_CANDIDATES failed candidates.
    abandoned: int = 0
    #: Frames not sent because the link had nobody to send to yet (a ``udpin:`` endpoint before its first
    #: peer); they are not in the tlog either.
    unsent_no_peer: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


def message_id(frame: bytes | bytearray, i: int = 0) -> int:
    """The message id of the complete frame at ``frame[i]`` (MAVLink 1 or 2)."""
    if frame[i] == MAGIC_V2:
        return frame[i + 7] | (frame[i + 8] << 8) | (frame[i + 9] << 16)
    return frame[i + 5]


def crc_ok(frame: bytes, msgid: int) -> bool | None:
    """Whether the frame's checksum is right; None when the id is unknown (no CRC_EXTRA to check with)."""
    return crc_ok_at(frame, frame.translate(REVERSE_BITS), 0, len(frame), msgid)


def crc_ok_at(buf: bytes | bytearray, reflected: bytes | bytearray, i: int, total: int, msgid: int) -> bool | None:
    """:func:`crc_ok` of the ``total`` bytes at ``buf[i]``, with ``reflected = buf.translate(REVERSE_BITS)``."""
    extra = _CRC_EXTRA_REFLECTED.get(msgid)
    if extra is None:
        return None
    start = i + total - CHECKSUM_LEN - (SIGNATURE_LEN if buf[i] == MAGIC_V2 and buf[i + 2] & IFLAG_SIGNED else 0)
    # crc_hqx of reflected bytes is the X.25 CRC bit-reflected: compare it with the reflected stored bytes
    # (high byte first) rather than reflect it back (mavwire.x25_crc does that; a test holds them equal).
    return crc_hqx(extra, crc_hqx(reflected[i + 1 : start], 0xFFFF)) == (reflected[start] << 8) | reflected[start + 1]


#: What the scanner hands on: (decoded message, its raw frame).
Deliver = Callable[[object, bytes], None]


class FrameScanner:
    """Cuts frames out of bytes, checks, decodes, verifies and logs them, counting into ``stats``."""

    def __init__(
        self,
        stats: LinkStats,
        verifier: signing.SignatureVerifier | None = None,
        tlog: TlogWriter | None = None,
        wanted: frozenset[int] | None = None,
        fast_decode: bool = False,
    ):
        self.stats = stats
        self.verifier = verifier
        self.tlog = tlog
        self.wanted = wanted
        self.fast = FAST_TYPES if fast_decode else {}
        self._decoder = mavlink.MAVLink(None)  # never given a key: signatures are the verifier's

    def scan(self, buf: bytes | bytearray, deliver: Deliver, final: bool) -> int:
        """Deliver every good frame of ``buf`` in order; returns the bytes consumed.

        ``final``: ``buf`` is a whole datagram (whatever is left at its end is junk, and the datagram
        counts as ``truncated``); otherwise an incomplete frame at the end stays for the next read.
        """
        stats = self.stats
        i, n = 0, len(buf)
        failed = 0
        reflected = buf.translate(REVERSE_BITS)  # once: every candidate's CRC is a slice of it
        fast, wanted, tlog, verifier = self.fast, self.wanted, self.tlog, self.verifier
        mutable = type(buf) is not bytes  # a stream's buffer: its frames are copied out
        while i < n:
            if failed > MAX_FAILED_CANDIDATES:  # garbage: what is left of it costs nothing more
                stats.abandoned += 1
                stats.junk_bytes += n - i
                return n
            total = frame_length(buf, i)
            if total < 0:
                failed += buf[i] in _MAGICS  # a magic byte whose header no MAVLink version defines
                nxt = next_magic(buf, i + 1)
                stats.junk_bytes += nxt - i
                i = nxt
                continue
            if total == 0 or n - i < total:
                break
            msgid = message_id(buf, i)
            good = crc_ok_at(buf, reflected, i, total, msgid)
            if not good:  # a wrong CRC, or an id outside the dialect (no CRC_EXTRA: nothing can vouch for it)
                if good is None:
                    stats.unknown_ids += 1
                else:
                    stats.bad_frames += 1
                failed += 1
                nxt = next_magic(buf, i + 1)
                stats.junk_bytes += nxt - i
                i = nxt
                continue
            frame = bytes(buf[i : i + total]) if mutable else buf[i : i + total]
            if wanted is not None and msgid not in wanted:
                stats.skipped += 1
                i += total
                if tlog is not None:
                    tlog.write(frame)
                continue
            try:
                msg = decode_fast(frame, msgid) if msgid in fast else self._decoder.decode(bytearray(frame))
            except Exception:  # MAVError and anything else a hostile frame provokes
                stats.bad_frames += 1
                failed += 1
                nxt = next_magic(buf, i + 1)
                stats.junk_bytes += nxt - i
                i = nxt
                continue
            i += total
            if tlog is not None:
                tlog.write(frame)
            if verifier is not None and verifier.check(frame) is not signing.Verdict.ACCEPTED:
                stats.rejected_signing += 1
                continue
            stats.frames_in += 1
            deliver(msg, frame)
        if final and i < n:
            stats.truncated += 1
            stats.junk_bytes += n - i
            return n
        return i
