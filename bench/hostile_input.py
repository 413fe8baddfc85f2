"""Hostile input for ``qnav bench hostile`` and the robustness tests: valid frames to mutate, fuzzed datagrams
made of them, frames posing as the vehicle with hostile values, and the 64 KB flood datagram."""

from __future__ import annotations

import math
import struct

import numpy as np
from qnav.link.protocol import mavlink

#: One flood datagram: the frame scanner's worst case before it scanned linearly (a magic byte and a zero
#: length, 32 768 times over).
#: The largest UDP datagram over IPv4 carries 65 507 bytes; a larger one is refused by the sender's kernel.
MAX_UDP_PAYLOAD = 65_507
FLOOD_DATAGRAM = b"\xfe\x00" * (MAX_UDP_PAYLOAD // 2)
#: A wrong signing key for the signed variants (the genuine peers use another).
FORGED_KEY = bytes(range(32))
#: The genuine peers' signing key in the signed measurements (sim and runtime share it).
GENUINE_KEY = bytes(range(100, 132))


# ------------------------------------------------------------------------------------------ the fuzzer
#: Who the valid frames of :func:`templates` come from: a GCS, the vehicle itself, a stranger, system 0.
SENDERS = ((255, 190), (1, 1), (42, 7), (0, 0))


def templates(forged: bool = False, senders=SENDERS) -> list[bytes]:
    """Valid frames to mutate: ours, other targets, other senders, NaN and out-of-range fields, MAVLink 1;
    ``forged``: also commands and setpoints for the vehicle signed with a key nobody uses (for a peer that
    requires signing — to one that does not they are plain, valid commands)."""
    out = []
    for sysid, compid in senders:
        m = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        out += [
            m.heartbeat_encode(6, 8, 0, 0, 0).pack(m),
            m.command_long_encode(7, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(m),
            m.command_long_encode(1, 9, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 15, 0, 0, 0, 0, 0).pack(m),
            m.set_position_target_local_ned_encode(0, 3, 1, 1, 0x0DF8, 5.0, 5.0, 0, 0, 0, 0, 0, 0, 0, 0, 0).pack(m),
            m.param_set_encode(2, 1, b"SIM_KAPPA", 0.0, 9).pack(m),
        ]
    nan, inf = math.nan, math.inf
    m = mavlink.MAVLink(None, srcSystem=200, srcComponent=1)
    out += [  # addressed to the vehicle, with hostile values: every one must be refused
        m.set_position_target_local_ned_encode(0, 1, 1, 1, 0x0DF8, nan, 5.0, 0, 0, 0, 0, 0, 0, 0, 0, 0).pack(m),
        m.set_position_target_local_ned_encode(0, 1, 1, 1, 0x0DF8, 5.0, inf, 0, 0, 0, 0, 0, 0, 0, 0, 0).pack(m),
        m.set_position_target_local_ned_encode(0, 1, 1, 77, 0x0DF8, 5.0, 5.0, 0, 0, 0, 0, 0, 0, 0, 0, 0).pack(m),
        m.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, nan, nan, 0, 0, 0, 0, 0).pack(m),
        m.command_long_encode(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, nan, nan, 0, 0, 0, 0, 0).pack(m),
        m.command_long_encode(1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, nan, nan, 0, 0, 0, 0, 0).pack(m),
        m.command_long_encode(1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 32, 1e30, 0, 0, 0, 0, 0).pack(m),
        m.command_long_encode(1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 32, 3e9, 0, 0, 0, 0, 0).pack(m),
        m.command_long_encode(1, 1, mavlink.MAV_CMD_DO_REPOSITION, 0, -1, 1, 0, 0, 1e30, nan, 0).pack(m),
        m.command_int_encode(1, 1, 0, mavlink.MAV_CMD_DO_SET_MODE, 0, 0, nan, nan, 0, 0, 0, 0, 0).pack(m),
        m.param_set_encode(1, 1, b"SIM_KAPPA", nan, 9).pack(m),
        m.param_set_encode(1, 1, b"SIM_KAPPA", 1e30, 9).pack(m),
        m.param_set_encode(1, 1, b"SIM_SPEEDUP", 1e30, 9).pack(m),
        m.param_set_encode(1, 1, b"GUID_TIMEOUT", -inf, 9).pack(m),
        m.debug_vect_encode(b"GOAL", 0, 1e30, 5.0, 3.0).pack(m),
        m.obstacle_distance_3d_encode(0xFFFFFFFF, 0, mavlink.MAV_FRAME_LOCAL_NED, 999, nan, 3.0, 0, 0, 80).pack(m),
        m.distance_sensor_encode(0, 0, 1500, 65535, 0, 9, 99, 255).pack(m),
        m.statustext_encode(6, b"\xff\xfe not utf-8 \x00").pack(m),
    ]
    v1 = mavlink.MAVLink(None, srcSystem=9, srcComponent=9)
    out.append(v1.heartbeat_encode(6, 8, 0, 0, 0).pack(v1, force_mavlink1=True))
    if forged:
        from qnav.link import signing

        f = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        signing.configure_outgoing(f, FORGED_KEY, 3)
        out += [
            f.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0).pack(f),
            f.set_position_target_local_ned_encode(0, 1, 1, 1, 0x0DF8, 5.0, 5.0, 0, 0, 0, 0, 0, 0, 0, 0, 0).pack(f),
        ]
    return out


def _unknown_id(rng: np.random.Generator) -> bytes:
    payload = rng.bytes(int(rng.integers(0, 40)))
    msgid = int(rng.integers(60000, 1 << 24))
    header = struct.pack("<BBBBBBB", 0xFD, len(payload), 0, 0, 0, 255, 190) + msgid.to_bytes(3, "little")
    return header + payload + rng.bytes(2)


def hostile_datagrams(rng: np.random.Generator, n: int, frames: list[bytes], flood_every: int = 0) -> list[bytes]:
    """``n`` fuzzed datagrams from ``frames`` (see :func:`templates`); one in ``flood_every`` (0: none), drawn
    at random, a 64 KB ``FE 00`` flood datagram."""
    out = []
    for _ in range(n):
        if flood_every and int(rng.integers(0, flood_every)) == 0:
            out.append(FLOOD_DATAGRAM)
            continue
        kind = int(rng.integers(0, 10))
        t = frames[int(rng.integers(0, len(frames)))]
        if kind == 0:  # random bytes
            d = rng.bytes(int(rng.integers(1, 300)))
        elif kind == 1:  # truncated frame
            d = t[: int(rng.integers(1, len(t)))]
        elif kind == 2:  # bad CRC / flipped bits
            b = bytearray(t)
            for _ in range(int(rng.integers(1, 4))):
                b[int(rng.integers(0, len(b)))] ^= 1 << int(rng.integers(0, 8))
            d = bytes(b)
        elif kind == 3:  # unknown message id
            d = _unknown_id(rng)
        elif kind == 4:  # bad incompatibility flags / absurd length
            b = bytearray(t)
            if b[0] == 0xFD:
                b[2] = int(rng.integers(2, 256))
            b[1] = 255
            d = bytes(b)
        elif kind == 5:  # junk around a valid frame, several frames per datagram
            d = rng.bytes(int(rng.integers(0, 30))) + t + b"\xfd" + rng.bytes(5) + t[: len(t) // 2]
        elif kind == 6:  # oversized datagram, now and then
            d = rng.bytes(int(rng.integers(1000, 4000)))
        else:  # valid frames of other systems, hostile values for ours, forged signatures
            d = t
        out.append(d)
    return out


def vehicle_lookalikes(forger) -> list[bytes]:
    """Frames posing as the vehicle with hostile values (what the runtime must sanitise)."""
    nan, inf = math.nan, math.inf
    f = []
    for msg in (
        forger.local_position_ned_encode(0, nan, 1.0, 0.0, 0.0, 0.0, 0.0),
        forger.local_position_ned_encode(0, 1.0, inf, 0.0, 0.0, 0.0, 0.0),
        forger.obstacle_distance_3d_encode(0xFFFFFFFF, 0, mavlink.MAV_FRAME_LOCAL_NED, 77, nan, 3.0, 0, 0, 80),
        forger.obstacle_distance_3d_encode(0, 0, mavlink.MAV_FRAME_BODY_FRD, 79, 1.0, 1.0, 0.0, 0.0, 80.0),
        forger.debug_vect_encode(b"GOAL", 0, 1e30, 10.0, 3.0),
        forger.distance_sensor_encode(0, 0, 1500, 65535, 0, 9, 99, 255),
        forger.param_value_encode(b"SIM_SCALE", nan, 9, 14, 0),
    ):
        f.append(msg.pack(forger))
    return f


def companion_goals() -> list[bytes]:
    """Goals a ground station sends to the companion (component 191) that it must refuse: outside the map (the
    runtime's rate-limited notice "qnav: goal outside the map, ignored"), non-finite, in another frame."""
    from qnav.link.protocol import RUNTIME_COMPONENT_ID

    nan = math.nan
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    out = []
    for frame, north, east in ((mavlink.MAV_FRAME_LOCAL_NED, -500.0, 9000.0), (mavlink.MAV_FRAME_LOCAL_NED, 1e30, 5.0),
                               (mavlink.MAV_FRAME_LOCAL_NED, nan, 5.0), (mavlink.MAV_FRAME_BODY_NED, 5.0, 5.0)):
        out.append(gcs.set_position_target_local_ned_encode(0, 1, RUNTIME_COMPONENT_ID, frame, 0x0DF8, north, east,
                                                            0, 0, 0, 0, 0, 0, 0, 0, 0).pack(gcs))
    return out
