"""The runtime's per-step messages decoded straight from the frame's bytes.

Every control step reads one LOCAL_POSITION_NED, eight DISTANCE_SENSOR, up to six OBSTACLE_DISTANCE_3D and a
DEBUG_VECT goal. pymavlink's generic decode costs ≈ 10 µs a frame (it checks the CRC the scanner has already
checked, builds a header object and keeps copies of the buffer), most of a step's telemetry time. These four
are decoded by the frame scanner's compiled loop (``FrameReader`` in ``core/_hotpath.c``, which holds their
wire layouts) into the slotted classes here: the same fields, with the same values and types, as pymavlink's
message, and the methods the link's users call (``get_msgId``, ``get_type``, ``get_srcSystem``,
``get_srcComponent``, ``get_seq``, ``to_dict``). Every other message still goes through pymavlink;
``tests/test_fastdecode.py`` holds each layout to pymavlink's format and every field of every fast message to
pymavlink's decode of the same frame (random payloads, truncated MAVLink 2 payloads, MAVLink 1 frames,
over-long payloads).

The wire layouts are MAVLink's: the base fields sorted by type size (stable), the MAVLink 2 extension fields
after them in declaration order; a MAVLink 2 payload may be cut after its last non-zero byte (zeros are
appended back) and bytes past the message's length are ignored, as pymavlink does.
"""

from __future__ import annotations

from qnav.core.state import _hotpath  # the compiled step path, imported and checked there


class FastMessage:
    """A decoded message of one of the fast types; fields are attributes, as on pymavlink's messages."""

    __slots__ = ("_seq", "_src_component", "_src_system")
    #: The MAVLink message id, name and field names (declaration order); the compiled reader fills them.
    msgid = -1
    msgname = ""
    fieldnames: tuple[str, ...] = ()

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


class LocalPositionNed(FastMessage):
    __slots__ = ("time_boot_ms", "vx", "vy", "vz", "x", "y", "z")
    msgid = 32
    msgname = "LOCAL_POSITION_NED"
    fieldnames = ("time_boot_ms", "x", "y", "z", "vx", "vy", "vz")


class DistanceSensor(FastMessage):
    __slots__ = ("covariance", "current_distance", "horizontal_fov", "id", "max_distance", "min_distance",
                 "orientation", "quaternion", "signal_quality", "time_boot_ms", "type", "vertical_fov")
    msgid = 132
    msgname = "DISTANCE_SENSOR"
    fieldnames = ("time_boot_ms", "min_distance", "max_distance", "current_distance", "type", "id", "orientation",
                  "covariance", "horizontal_fov", "vertical_fov", "quaternion", "signal_quality")


class ObstacleDistance3d(FastMessage):
    __slots__ = ("frame", "max_distance", "min_distance", "obstacle_id", "sensor_type", "time_boot_ms", "x", "y",
                 "z")
    msgid = 11037
    msgname = "OBSTACLE_DISTANCE_3D"
    fieldnames = ("time_boot_ms", "sensor_type", "frame", "obstacle_id", "x", "y", "z", "min_distance",
                  "max_distance")


class DebugVect(FastMessage):
    __slots__ = ("name", "time_usec", "x", "y", "z")
    msgid = 250
    msgname = "DEBUG_VECT"
    fieldnames = ("name", "time_usec", "x", "y", "z")


#: The fast types by message id.
FAST_TYPES: dict[int, type[FastMessage]] = {
    cls.msgid: cls for cls in (LocalPositionNed, DistanceSensor, ObstacleDistance3d, DebugVect)
}
#: Each fast type's wire layout as a ``struct`` format, as the compiled reader holds it.
WIRE_FORMATS: dict[int, str] = dict(_hotpath.FAST_WIRE_FORMATS)


def _not_fast(frame: bytes):
    raise ValueError(f"message id of frame {frame[:10].hex()} is not a fast type")


#: A reader of the fast types alone (a frame of any other id is refused).
_READER = _hotpath.FrameReader({}, None, FAST_TYPES, _not_fast, 0)


def decode_fast(frame: bytes) -> FastMessage:
    """The message of one complete frame (bytes) whose id is in :data:`FAST_TYPES` (its CRC is not checked)."""
    return _READER.decode(frame)
