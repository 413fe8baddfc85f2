"""The runtime's per-step messages decoded straight from the frame's bytes.

Every control step reads one LOCAL_POSITION_NED, eight DISTANCE_SENSOR, up to six OBSTACLE_DISTANCE_3D and a
DEBUG_VECT goal. pymavlink's generic decode costs ≈ 10 µs a frame (it checks the CRC the scanner has already
checked, builds a header object and keeps copies of the buffer), most of a step's telemetry time. Here each of
those four messages is one ``struct`` unpack of the (zero-padded) payload into a slotted object that carries
the same fields, with the same values and types, as pymavlink's message, and the methods the link's users
call (``get_msgId``, ``get_type``, ``get_srcSystem``, ``get_srcComponent``, ``get_seq``, ``to_dict``).
Every other message still goes through pymavlink; ``tests/test_fastdecode.py`` holds every field of every
fast message to pymavlink's decode of the same frame (random payloads, truncated MAVLink 2 payloads,
MAVLink 1 frames, over-long payloads).

The wire layouts are MAVLink's: the base fields sorted by type size (stable), the MAVLink 2 extension fields
after them in declaration order; a MAVLink 2 payload may be cut after its last non-zero byte (zeros are
appended back) and bytes past the message's length are ignored, as pymavlink does.
"""

from __future__ import annotations

import struct

from qnav.link.mavwire import HEADER_V1_LEN, HEADER_V2_LEN, MAGIC_V2


class FastMessage:
    """A decoded message of one of the fast types; fields are attributes, as on pymavlink's messages."""

    __slots__ = ("_seq", "_src_component", "_src_system")
    #: The MAVLink message id, name, field names (declaration order) and payload struct (wire order).
    msgid = -1
    msgname = ""
    fieldnames: tuple[str, ...] = ()
    unpacker = struct.Struct("<")

    def get_msgId(self) -> int:  # pymavlink's names
        return self.msgid

    def get_type(self) -> str:
        return self.msgname

    def get_srcSystem(self) -> int:
        return self._src_system

    def get_srcComponent(self) -> int:
        return self._src_component

    def get_seq(self) -> int:
        return self._seq

    def get_fieldnames(self) -> tuple[str, ...]:
        return self.fieldnames

    def to_dict(self) -> dict:
        d: dict = {"mavpackettype": self.msgname}
        for name in self.fieldnames:
            d[name] = getattr(self, name)
        return d

    def __repr__(self) -> str:
        fields = ", ".join(f"{k} : {getattr(self, k)}" for k in self.fieldnames)
        return f"{self.msgname} {{{fields}}}"

    def _fill(self, values: tuple) -> None:
        raise NotImplementedError


class LocalPositionNed(FastMessage):
    __slots__ = ("time_boot_ms", "vx", "vy", "vz", "x", "y", "z")
    msgid = 32
    msgname = "LOCAL_POSITION_NED"
    fieldnames = ("time_boot_ms", "x", "y", "z", "vx", "vy", "vz")
    unpacker = struct.Struct("<Iffffff")

    def _fill(self, v: tuple) -> None:
        self.time_boot_ms, self.x, self.y, self.z, self.vx, self.vy, self.vz = v


class DistanceSensor(FastMessage):
    __slots__ = ("covariance", "current_distance", "horizontal_fov", "id", "max_distance", "min_distance",
                 "orientation", "quaternion", "signal_quality", "time_boot_ms", "type", "vertical_fov")
    msgid = 132
    msgname = "DISTANCE_SENSOR"
    fieldnames = ("time_boot_ms", "min_distance", "max_distance", "current_distance", "type", "id", "orientation",
                  "covariance", "horizontal_fov", "vertical_fov", "quaternion", "signal_quality")
    unpacker = struct.Struct("<IHHHBBBBff4fB")

    def _fill(self, v: tuple) -> None:
        (self.time_boot_ms, self.min_distance, self.max_distance, self.current_distance, self.type, self.id,
         self.orientation, self.covariance, self.horizontal_fov, self.vertical_fov) = v[:10]
        self.quaternion = list(v[10:14])
        self.signal_quality = v[14]


class ObstacleDistance3d(FastMessage):
    __slots__ = ("frame", "max_distance", "min_distance", "obstacle_id", "sensor_type", "time_boot_ms", "x", "y",
                 "z")
    msgid = 11037
    msgname = "OBSTACLE_DISTANCE_3D"
    fieldnames = ("time_boot_ms", "sensor_type", "frame", "obstacle_id", "x", "y", "z", "min_distance",
                  "max_distance")
    unpacker = struct.Struct("<IfffffHBB")

    def _fill(self, v: tuple) -> None:
        (self.time_boot_ms, self.x, self.y, self.z, self.min_distance, self.max_distance, self.obstacle_id,
         self.sensor_type, self.frame) = v


class DebugVect(FastMessage):
    __slots__ = ("name", "time_usec", "x", "y", "z")
    msgid = 250
    msgname = "DEBUG_VECT"
    fieldnames = ("name", "time_usec", "x", "y", "z")
    unpacker = struct.Struct("<Qfff10s")

    def _fill(self, v: tuple) -> None:
        self.time_usec, self.x, self.y, self.z, raw = v
        # pymavlink: up to the first NUL, ASCII with replacement characters
        self.name = raw.split(b"\x00", 1)[0].decode("ascii", errors="replace")


#: The fast types by message id.
FAST_TYPES: dict[int, type[FastMessage]] = {
    cls.msgid: cls for cls in (LocalPositionNed, DistanceSensor, ObstacleDistance3d, DebugVect)
}
#: Per fast id: the class, its payload struct's ``unpack_from``, the payload's full size and as many zeros.
_LAYOUTS = {msgid: (cls, cls.unpacker.unpack_from, cls.unpacker.size, bytes(cls.unpacker.size))
            for msgid, cls in FAST_TYPES.items()}


def decode_fast(frame: bytes, msgid: int) -> FastMessage:
    """The message of a complete, CRC-checked frame whose id is in :data:`FAST_TYPES`."""
    cls, unpack_from, size, zeros = _LAYOUTS[msgid]
    if frame[0] == MAGIC_V2:
        start = HEADER_V2_LEN
        seq, sysid, compid = frame[4], frame[5], frame[6]
    else:
        start = HEADER_V1_LEN
        seq, sysid, compid = frame[2], frame[3], frame[4]
    n = frame[1]  # a MAVLink 2 payload may be cut after its last non-zero byte, or longer than this version's
    msg = cls.__new__(cls)
    msg._fill(unpack_from(frame, start) if n >= size else unpack_from(frame[start : start + n] + zeros))
    msg._seq, msg._src_system, msg._src_component = seq, sysid, compid
    return msg
