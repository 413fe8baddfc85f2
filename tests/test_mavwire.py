"""The MAVLink wire format module (qnav.link.mavwire) against pymavlink's own frames and CRC."""

from __future__ import annotations

import os

from hypothesis import given
from hypothesis import strategies as st

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v10 import ardupilotmega as mavlink1
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from qnav.link import mavwire, signing


@given(st.binary(min_size=0, max_size=300))
def test_x25_crc_equals_pymavlink(data):
    assert mavwire.x25_crc(data) == mavlink.x25crc(data).crc


@given(st.binary(min_size=1, max_size=300), st.integers(0, 255))
def test_the_compiled_frame_checksum_is_the_x25_crc(body, extra):
    """The C checksum the packers append (core/_hotpath.c) is the X.25 CRC of all but the magic byte and then
    CRC_EXTRA, low byte first."""
    from qnav.core.state import _hotpath

    frame = _hotpath.append_crc(body, extra)
    assert frame[:-2] == body
    assert int.from_bytes(frame[-2:], "little") == mavwire.x25_crc(body[1:] + bytes((extra,)))
    assert _hotpath.append_crc(bytearray(body), extra) == frame


def test_the_compiled_frame_checksum_refuses_what_is_not_a_frame():
    import pytest
    from qnav.core.state import _hotpath

    for body, extra, error in ((b"", 1, ValueError), (b"\xfd", 256, ValueError), (b"\xfd", -1, ValueError),
                               ("text", 1, TypeError)):
        with pytest.raises(error):
            _hotpath.append_crc(body, extra)


def _frames() -> list[bytes]:
    v2 = mavlink.MAVLink(None, srcSystem=3, srcComponent=7)
    signed = mavlink.MAVLink(None, srcSystem=3, srcComponent=7)
    signing.configure_outgoing(signed, bytes(range(32)), 5)
    v1 = mavlink1.MAVLink(None, srcSystem=3, srcComponent=7)
    msgs = [
        mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3),
        mavlink.MAVLink_statustext_message(6, b"qnav: wire format"),
        mavlink.MAVLink_local_position_ned_message(1234, 1.5, -2.0, 0.0, 0.1, 0.2, 0.0),
    ]
    out = [m.pack(v2) for m in msgs] + [m.pack(signed) for m in msgs]
    out.append(mavlink1.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(v1))
    return out


def test_frame_length_of_real_frames():
    """MAVLink 1, 2 and signed 2 frames: the whole frame, from the header alone; 0 before it is known."""
    frames = _frames()
    assert sum(f[0] == mavwire.MAGIC_V2 and bool(f[2] & mavwire.IFLAG_SIGNED) for f in frames) == 3
    assert sum(f[0] == mavwire.MAGIC_V1 for f in frames) == 1
    for frame in frames:
        assert mavwire.frame_length(frame, 0) == len(frame)
        assert mavwire.frame_length(b"junk" + frame, 4) == len(frame)
        assert mavwire.frame_length(frame[:1], 0) == 0
        if frame[0] == mavwire.MAGIC_V2:
            assert mavwire.frame_length(frame[:2], 0) == 0
            unsigned = frame[:2] + bytes((frame[2] & ~mavwire.IFLAG_SIGNED,))
            signature = mavwire.SIGNATURE_LEN if frame[2] & mavwire.IFLAG_SIGNED else 0
            assert mavwire.frame_length(unsigned, 0) == len(frame) - signature


def test_no_frame_starts_at_other_bytes_or_unknown_flags():
    assert mavwire.frame_length(b"\x00\x10\x00", 0) == -1
    assert mavwire.frame_length(b"\xfd\x10\x02", 0) == -1  # incompatibility flag 0x02 is not defined
    assert mavwire.frame_length(b"\xfd\x10\x01", 0) == 10 + 16 + 2 + 13
    assert mavwire.frame_length(b"\xfe\x10", 0) == 6 + 16 + 2


def test_next_magic():
    assert mavwire.next_magic(b"ab\xfecd\xfd", 0) == 2
    assert mavwire.next_magic(b"ab\xfecd\xfd", 3) == 5
    assert mavwire.next_magic(b"abcd", 1) == 4
