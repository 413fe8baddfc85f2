"""The MAVLink wire format, written once for the sim's front end, its packers and the runtime's link.

Frame layouts (MAVLink 1: ``FE len seq sys comp id payload crc``; MAVLink 2: ``FD len incompat compat seq
sys comp id(24 bit) payload crc [signature]``), the X.25 CRC (CRC-16/MCRF4XX) and the one function that
finds where a frame in a byte buffer ends. Decoding stays with pymavlink; what to count and whom to trust
stays with each link.
"""

from __future__ import annotations

import binascii
import re
import struct

MAGIC_V2 = 0xFD
MAGIC_V1 = 0xFE
#: Bytes before the payload: MAVLink 2 and MAVLink 1.
HEADER_V2_LEN = 10
HEADER_V1_LEN = 6
CHECKSUM_LEN = 2
#: link id (1) + timestamp (6) + signature (6), after the checksum of a signed MAVLink 2 frame.
SIGNATURE_LEN = 13
#: The only MAVLink 2 incompatibility flag there is: the frame is signed.
IFLAG_SIGNED = 0x01
#: The MAVLink 2 header as one struct: magic, length, incompat, compat, seq, sysid, compid, msgid low 16 bits,
#: msgid high 8 bits.
HEADER_V2 = struct.Struct("<BBBBBBBHB")
#: Bit reversal of every byte value.
REVERSE_BITS = bytes(int(f"{i:08b}"[::-1], 2) for i in range(256))

_MAGIC = re.compile(b"[\xfd\xfe]")


def x25_crc(data: bytes) -> int:
    """MAVLink's CRC-16/MCRF4XX (X.25, reflected polynomial 0x1021, init 0xFFFF) of ``data``.

    ``binascii.crc_hqx`` is the same polynomial unreflected, in C: reflecting every input byte and
    the result gives the reflected CRC (equal to pymavlink's ``x25crc``; tests prove it).
    """
    c = binascii.crc_hqx(data.translate(REVERSE_BITS), 0xFFFF)
    return (REVERSE_BITS[c & 0xFF] << 8) | REVERSE_BITS[c >> 8]


def frame_length(buf: bytes | bytearray, i: int) -> int:
    """The length of the frame that starts at ``buf[i]``, all of it (header, payload, CRC, signature).

    0: ``buf`` ends before the length is known. −1: no frame starts here (not a magic byte, or MAVLink 2
    incompatibility flags no MAVLink version defines). A positive length is only what the header claims;
    the CRC, checked by the decoder, says whether it is a frame.
    """
    b = buf[i]
    if b == MAGIC_V2:
        if len(buf) - i < 3:
            return 0
        flags = buf[i + 2]
        if flags & ~IFLAG_SIGNED:
            return -1
        return HEADER_V2_LEN + buf[i + 1] + CHECKSUM_LEN + (SIGNATURE_LEN if flags else 0)
    if b == MAGIC_V1:
        if len(buf) - i < 2:
            return 0
        return HEADER_V1_LEN + buf[i + 1] + CHECKSUM_LEN
    return -1


def next_magic(buf: bytes | bytearray, start: int) -> int:
    """The index of the first byte at or after ``start`` that may begin a frame, else ``len(buf)``."""
    found = _MAGIC.search(buf, start)
    return len(buf) if found is None else found.start()
