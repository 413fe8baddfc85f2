"""The one frame scanner (link/framing.py) that every qnav endpoint reads with: good frames out of garbage,
each candidate's CRC checked before anything is decoded, the scan resumed at the next magic byte."""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

from hypothesis import given
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from qnav.link import signing
from qnav.link.framing import MAX_FAILED_CANDIDATES, FrameScanner, LinkStats, crc_ok, crc_ok_at
from qnav.link.mavwire import REVERSE_BITS, x25_crc


def _frames(n: int = 3, key: bytes | None = None) -> list[bytes]:
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    if key is not None:
        signing.configure_outgoing(mav, key)
    out = []
    for k in range(n):
        out.append(mav.heartbeat_encode(10, 3, 0, k, 4).pack(mav))
        mav.seq = (mav.seq + 1) % 256
    return out


class _CountingDecoder:
    def __init__(self, real):
        self.real, self.calls = real, 0

    def decode(self, buf):
        self.calls += 1
        return self.real.decode(buf)


@given(st.sampled_from([0, 32, 132, 250, 11037]), st.binary(min_size=0, max_size=60), st.integers(0, 0xFFFF),
       st.booleans(), st.binary(min_size=0, max_size=20))
def test_the_crc_check_is_the_x25_crc_of_the_frame_and_its_crc_extra(msgid, payload, crc, signed, before):
    """The check compares a bit-reflected CRC with the reflected stored bytes: the same verdict as computing
    the X.25 CRC and comparing it with the stored value, for right and wrong CRCs, anywhere in a buffer."""
    header = bytes((0xFD, len(payload), int(signed), 0, 7, 1, 1)) + msgid.to_bytes(3, "little")
    extra = mavlink.mavlink_map[msgid].crc_extra
    right = x25_crc(header[1:] + payload + bytes((extra,)))
    for stored in (right, crc):
        frame = header + payload + stored.to_bytes(2, "little") + (bytes(13) if signed else b"")
        assert crc_ok(frame, msgid) is (stored == right)
        buf = before + frame + b"\xfd\x00"
        assert crc_ok_at(buf, buf.translate(REVERSE_BITS), len(before), len(frame), msgid) is (stored == right)
    assert crc_ok(header + payload + bytes(2), 0xFFFFFF) is None  # an id outside the dialect: nothing to check


def _scanner(**kw) -> tuple[FrameScanner, _CountingDecoder]:
    scanner = FrameScanner(LinkStats(), **kw)
    counting = _CountingDecoder(scanner._decoder)
    scanner._decoder = counting
    return scanner, counting


def test_good_frames_come_out_of_garbage_in_order():
    scanner, dec = _scanner()
    frames = _frames(3)
    junk = b"\x00\x01" + b"\xfe\x00" * 30 + b"\xfd\x09\x00"  # magic bytes that start no frame: 31 candidates
    got = []
    used = scanner.scan(junk + frames[0] + junk + frames[1] + frames[2] + b"\xfd", lambda m, f: got.append(f), True)
    assert got == frames and dec.calls == 3
    s = scanner.stats
    assert s.frames_in == 3 and s.truncated == 1 and s.junk_bytes == 2 * len(junk) + 1 and used > 0


def test_a_flood_of_fe_00_costs_a_bounded_number_of_checks_and_is_never_decoded():
    """64 KB of ``FE 00``: 32 768 candidate MAVLink 1 frames. Each is refused by its CRC without a decode, the
    scan moves from one magic byte to the next, and after MAX_FAILED_CANDIDATES failures the rest of the
    datagram is junk: a frame hidden behind the flood goes too (a sender's datagram holds whole frames)."""
    scanner, dec = _scanner()
    flood = b"\xfe\x00" * 32_768
    got = []
    scanner.scan(flood + _frames(1)[0], lambda m, f: got.append(f), True)
    assert dec.calls == 0 and got == []
    s = scanner.stats
    assert s.bad_frames == MAX_FAILED_CANDIDATES + 1 and s.abandoned == 1
    assert s.junk_bytes == len(flood) + len(_frames(1)[0])
    # Below the cap, whatever the garbage, the good frames come out; the cap counts per datagram.
    scanner, dec = _scanner()
    frame = _frames(1)[0]
    scanner.scan(b"\xfe\x00" * MAX_FAILED_CANDIDATES + frame, lambda m, f: got.append(f), True)
    assert got == [frame] and scanner.stats.abandoned == 0
    scanner.scan(b"\xfe\x00" * MAX_FAILED_CANDIDATES + frame, lambda m, f: got.append(f), True)
    assert got == [frame, frame]


def test_unwanted_frames_are_skipped_undecoded_and_unknown_ids_counted():
    scanner, dec = _scanner(wanted=frozenset({mavlink.MAVLINK_MSG_ID_SYS_STATUS}))
    frames = _frames(2)
    unknown = bytearray(frames[0])
    unknown[7:10] = (0xFF, 0xFF, 0x00)  # message id 65535: not in the dialect
    got = []
    scanner.scan(bytes(unknown) + frames[1], lambda m, f: got.append(f), True)
    assert got == [] and dec.calls == 0
    assert scanner.stats.skipped == 1 and scanner.stats.unknown_ids == 1


def test_signed_frames_are_verified_after_the_crc_and_counted_when_refused():
    key = bytes(range(32))
    good, forged = _frames(1, key)[0], bytearray(_frames(1, bytes(32))[0])
    scanner, _ = _scanner(verifier=signing.SignatureVerifier(key))
    got = []
    scanner.scan(bytes(forged) + good, lambda m, f: got.append(f), True)
    assert got == [good] and scanner.stats.rejected_signing == 1 and scanner.stats.frames_in == 1


def test_a_stream_keeps_an_unfinished_frame_for_the_next_read():
    scanner, _ = _scanner()
    frame = _frames(1)[0]
    got = []
    used = scanner.scan(b"\x00" + frame[:7], lambda m, f: got.append(f), final=False)
    assert used == 1 and got == []
    assert scanner.scan(frame, lambda m, f: got.append(f), final=False) == len(frame) and got == [frame]


def test_a_tcp_server_keeps_a_bounded_number_of_clients():
    import socket
    import time

    from qnav.link.endpoint import MAX_TCP_CLIENTS
    from qnav.link.link import MavlinkLink

    link = MavlinkLink("tcpin:127.0.0.1:0", 1, 1)
    port = int(link.url.rsplit(":", 1)[1])
    clients = []
    try:
        for _ in range(MAX_TCP_CLIENTS + 5):
            c = socket.create_connection(("127.0.0.1", port))
            clients.append(c)
            c.sendall(b"\xfd\x09")  # half a frame each: a pending buffer per client
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline and len(link.peers) < min(len(clients), MAX_TCP_CLIENTS) \
                    and link.transport.refused_clients < len(clients) - MAX_TCP_CLIENTS:
                link.poll(0.05)
            link.poll(0.05)
        assert len(link.peers) == MAX_TCP_CLIENTS and link.transport.refused_clients == 5
        assert len(link._pending) <= MAX_TCP_CLIENTS
    finally:
        for c in clients:
            c.close()
        link.close()
