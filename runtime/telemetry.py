"""What the companion knows of the vehicle's world: the newest telemetry, sanitised, the map frame in scalars,
and the per-step latency record."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from qnav.core import state as S
from qnav.core.bounds import CORE
from qnav.core.frames import MapFrame
from qnav.link import protocol
from qnav.link.dialect import mavlink


# ------------------------------------------------------------------------------------------ frames
@dataclass(frozen=True)
class ScalarFrame:
    """A :class:`~qnav.core.frames.MapFrame` as two scalar affine maps for the per-step path.

    The coefficients are read off the MapFrame itself (its origin and the images of the unit vectors),
    so this is the same transform, evaluated with Python floats instead of small numpy arrays.
    """

    px_origin: tuple[float, float]  # px of NED (0, 0)
    px_per_north: tuple[float, float]
    px_per_east: tuple[float, float]
    ned_origin: tuple[float, float]  # NED of px (0, 0)
    ned_per_x: tuple[float, float]
    ned_per_y: tuple[float, float]
    down_m: float

    @classmethod
    def of(cls, frame: MapFrame) -> ScalarFrame:
        def pair(a: np.ndarray) -> tuple[float, float]:
            return float(a[0]), float(a[1])

        return cls(
            pair(frame.to_px(np.zeros(2))),
            pair(frame.delta_to_px(np.array([1.0, 0.0]))),
            pair(frame.delta_to_px(np.array([0.0, 1.0]))),
            pair(frame.to_ned(np.zeros(2))),
            pair(frame.delta_to_ned(np.array([1.0, 0.0]))),
            pair(frame.delta_to_ned(np.array([0.0, 1.0]))),
            float(frame.down_m),
        )

    def to_px(self, north: float, east: float) -> tuple[float, float]:
        o, a, b = self.px_origin, self.px_per_north, self.px_per_east
        return o[0] + north * a[0] + east * b[0], o[1] + north * a[1] + east * b[1]

    @property
    def ned_coefficients(self) -> tuple[float, float, float, float, float, float]:
        """:meth:`to_ned` as six numbers: the NED of px (0, 0), then d(NED)/dx, then d(NED)/dy."""
        return (*self.ned_origin, *self.ned_per_x, *self.ned_per_y)

    def to_ned(self, x: float, y: float) -> tuple[float, float]:
        o, a, b = self.ned_origin, self.ned_per_x, self.ned_per_y
        return o[0] + x * a[0] + y * b[0], o[1] + x * a[1] + y * b[1]


#: True for a finite number. The C function itself: no Python frame on the per-step path, and unlike ``v - v ==
#: 0.0`` it never makes numpy warn on a numpy ±inf.
finite = math.isfinite


def _names_goal(msg) -> bool:
    """Whether a DEBUG_VECT is qnav sim's goal (:func:`qnav.link.protocol.decode_goal`'s test)."""
    name = msg.name.decode(errors="replace") if isinstance(msg.name, bytes) else str(msg.name)
    return name.rstrip("\x00") == protocol.GOAL_DEBUG_VECT_NAME


#: A reported ground speed above this (m/s) is no rover's: the velocity is not taken.
MAX_SPEED_MS = 100.0
#: ATTITUDE yaw beyond ±(π + a rounding margin) rad, or a yaw rate beyond this (rad/s), is not taken.
MAX_YAW_RAD = math.pi + 1e-3
MAX_YAW_RATE = 50.0
#: At most this many obstacle tracks are kept (a peer cannot grow the state, nor the step's cost, without
#: bound): a new id beyond it replaces the track heard least recently. Worlds have at most 16 balls.
MAX_TRACKS = 64


# --------------------------------------------------------------------------------------- telemetry
class Telemetry:
    """The newest sensor values of the vehicle in map px, sanitised (every fix is counted)."""

    def __init__(self, frame: MapFrame, d_max_px: float, arena_px: tuple[float, float], obstacle_max_age_ms: int):
        self.frame = frame
        self.fast = ScalarFrame.of(frame)
        self.d_max = float(d_max_px)
        self.cm_to_px = float(protocol.cm_to_px(1.0, frame))
        self.width, self.height = float(arena_px[0]), float(arena_px[1])
        self.obstacle_max_age_ms = int(obstacle_max_age_ms)
        self.sensor_of_orientation = {int(o): i for i, o in enumerate(protocol.SENSOR_ORIENTATIONS)}
        self.x = self.y = math.nan
        self.down = float(frame.down_m)
        self.time_ms = -1
        self.position_rx_ns = 0
        self.position_wall = -math.inf
        self.ranges = [self.d_max] * S.N_RANGES
        self.range_time_ms = [-1] * S.N_RANGES
        #: Wall time (monotonic s) the last range reading arrived.
        self.ranges_wall = math.inf
        self.tracks: dict[int, list] = {}
        self.goal: tuple[float, float] | None = None
        self.goal_radius: float | None = None
        self._last_vect_goal: tuple[float, float] | None = None
        #: The raw (name, x, y, z) of the last DEBUG_VECT accepted as the goal: the same values again decode to
        #: the same goal and are skipped (a NaN never equals itself, so a key holding one never matches).
        self._last_vect_key: tuple | None = None
        self.sanitised: dict[str, int] = {}
        #: The vehicle's velocity in map px/s (LOCAL_POSITION_NED vx, vy) and its heading ψ (map px, rad) and
        #: yaw rate (rad/s) from ATTITUDE: what a rover's motion model starts from (docs/vehicle.md).
        self.velocity_px = (0.0, 0.0)
        self.heading_psi = math.nan
        self.yaw_rate = 0.0
        self.attitude_time_ms = -1

    def count(self, what: str) -> None:
        """One more fix of the kind ``what`` (the summary's ``sanitised``)."""
        self.sanitised[what] = self.sanitised.get(what, 0) + 1

    @property
    def have_position(self) -> bool:
        return self.time_ms >= 0

    @property
    def have_ranges(self) -> bool:
        return min(self.range_time_ms) >= 0

    def on_position(self, msg, rx_ns: int) -> bool:
        """LOCAL_POSITION_NED; True when it is a new, usable sample (a step may follow)."""
        north, east, down = msg.x, msg.y, msg.z
        if not (finite(north) and finite(east)):
            self.count("position_non_finite")
            return False
        t = int(msg.time_boot_ms)
        if t < self.time_ms:
            self.count("position_out_of_order")
            return False
        x, y = self.fast.to_px(north, east)
        if not (0.0 <= x <= self.width and 0.0 <= y <= self.height):
            self.count("position_outside_arena")
            x = min(max(x, 0.0), self.width)
            y = min(max(y, 0.0), self.height)
        self.x, self.y = x, y
        if finite(down):
            self.down = down
        self._take_velocity(msg.vx, msg.vy)
        new = t > self.time_ms
        self.time_ms = t
        self.position_rx_ns = rx_ns
        self.position_wall = time.monotonic()
        return new

    def _take_velocity(self, vn: float, ve: float) -> None:
        """LOCAL_POSITION_NED's velocity, kept when finite and within :data:`MAX_SPEED_MS` (else counted)."""
        if not (finite(vn) and finite(ve)) or math.hypot(vn, ve) > MAX_SPEED_MS:
            self.count("velocity_unusable")
            return
        scale = self.frame.scale
        self.velocity_px = (ve / scale, -vn / scale)

    def on_attitude(self, msg) -> None:
        """ATTITUDE: the heading (NED yaw → map px ψ) and yaw rate, when finite and within bounds."""
        yaw, rate = msg.yaw, msg.yawspeed
        if not (finite(yaw) and finite(rate)) or abs(yaw) > MAX_YAW_RAD or abs(rate) > MAX_YAW_RATE:
            self.count("attitude_unusable")
            return
        t = int(msg.time_boot_ms)
        if t < self.attitude_time_ms:
            self.count("attitude_out_of_order")
            return
        self.attitude_time_ms = t
        self.heading_psi = math.remainder(yaw - math.pi / 2.0, 2.0 * math.pi)
        self.yaw_rate = float(rate)

    def motion_summary(self) -> dict:
        """The last velocity and heading heard (m/s, degrees clockwise from north; None before any)."""
        vx, vy = self.velocity_px
        heading = None if math.isnan(self.heading_psi) else round(math.degrees(self.heading_psi + math.pi / 2) % 360, 2)
        return {"speed_ms": round(math.hypot(vx, vy) * self.frame.scale, 3), "heading_deg": heading,
                "yaw_rate": round(self.yaw_rate, 4), "attitude_time_ms": self.attitude_time_ms}

    def on_distance(self, msg) -> None:
        i = self.sensor_of_orientation.get(int(msg.orientation))
        if i is None:
            self.count("range_unknown_orientation")
            return
        cm = int(msg.current_distance)
        if msg.max_distance and cm > msg.max_distance:
            reading = self.d_max  # no return within range
        else:
            reading = cm * self.cm_to_px
            if reading > self.d_max:
                reading = self.d_max
        self.ranges[i] = reading
        self.range_time_ms[i] = int(msg.time_boot_ms)
        self.ranges_wall = time.monotonic()

    def on_obstacle(self, msg) -> None:
        if msg.frame != mavlink.MAV_FRAME_LOCAL_NED:
            self.count("obstacle_frame")
            return
        if not (finite(msg.x) and finite(msg.y)):
            self.count("obstacle_non_finite")
            return
        x, y = self.fast.to_px(msg.x, msg.y)
        lo_x, hi_x, lo_y, hi_y = -self.width, 2 * self.width, -self.height, 2 * self.height
        if not (lo_x <= x <= hi_x and lo_y <= y <= hi_y):
            self.count("obstacle_out_of_range")
            x, y = min(max(x, lo_x), hi_x), min(max(y, lo_y), hi_y)
        # Aged by when it was heard (the vehicle's position time at receipt), never by the sender's stamp.
        heard = self.time_ms
        track = self.tracks.get(int(msg.obstacle_id))
        if track is None:
            if len(self.tracks) >= MAX_TRACKS:
                stalest = min(self.tracks, key=lambda k: self.tracks[k][2])
                del self.tracks[stalest]
                self.count("obstacle_track_evicted")
            self.tracks[int(msg.obstacle_id)] = [x, y, heard]
        else:
            track[0], track[1], track[2] = x, y, heard

    def on_goal_vect(self, msg) -> bool:
        """DEBUG_VECT "GOAL" (qnav sim); True when it moved the goal (a repeated value does not)."""
        key = (msg.name, msg.x, msg.y, msg.z)
        if key == self._last_vect_key:  # the last accepted goal again, as in nearly every step: nothing new
            return False
        if not (finite(msg.x) and finite(msg.y)):  # before any arithmetic: numpy warns on ±inf
            if _names_goal(msg):
                self.count("goal_non_finite")
            return False
        decoded = protocol.decode_goal(msg, self.frame)
        if decoded is None:
            return False
        (gx, gy), radius = decoded
        goal = (float(gx), float(gy))
        if not (finite(goal[0]) and finite(goal[1])):
            self.count("goal_non_finite")
            return False
        if not (0.0 <= goal[0] <= self.width and 0.0 <= goal[1] <= self.height):
            self.count("goal_out_of_range")
            return False
        if CORE["goal_radius_px"].contains(radius):
            self.goal_radius = radius
        self._last_vect_key = key
        if goal == self._last_vect_goal:
            return False
        self._last_vect_goal = goal
        return True

    @property
    def vehicle_goal(self) -> tuple[float, float] | None:
        return self._last_vect_goal

    def obstacles(self) -> list[tuple[float, float]]:
        """Tracks heard within the age limit of the current position time, in id order of arrival."""
        oldest = self.time_ms - self.obstacle_max_age_ms
        return [(t[0], t[1]) for t in self.tracks.values() if t[2] >= oldest]

    def sensors_fresh(self, max_age_ms: float) -> bool:
        return min(self.range_time_ms) >= self.time_ms - max_age_ms


# ------------------------------------------------------------------------------------------ timing
class LatencyRecorder:
    """Per-step times in ns, kept in preallocated arrays (doubled when full)."""

    def __init__(self, capacity: int = 1 << 14):
        self.step = np.zeros(capacity, dtype=np.int64)
        self.decode = np.zeros(capacity, dtype=np.int64)
        self.inference = np.zeros(capacity, dtype=np.int64)
        self.n = 0

    def record(self, step_ns: int, decode_ns: int, inference_ns: int) -> None:
        if self.n == len(self.step):
            for name in ("step", "decode", "inference"):
                a = getattr(self, name)
                setattr(self, name, np.concatenate([a, np.zeros_like(a)]))
        i = self.n
        self.step[i] = step_ns
        self.decode[i] = decode_ns
        self.inference[i] = inference_ns
        self.n = i + 1

    @staticmethod
    def percentiles(ns: np.ndarray) -> dict[str, float | None]:
        if len(ns) == 0:
            return {"p50": None, "p99": None, "p99.9": None, "max": None, "mean": None}
        us = ns / 1000.0
        p50, p99, p999 = np.percentile(us, [50, 99, 99.9])
        return {
            "p50": round(float(p50), 2),
            "p99": round(float(p99), 2),
            "p99.9": round(float(p999), 2),
            "max": round(float(us.max()), 2),
            "mean": round(float(us.mean()), 2),
        }

    def summary(self) -> dict:
        n = self.n
        return {
            "telemetry_in_to_setpoint_out": self.percentiles(self.step[:n]),
            "position_decoded_to_setpoint_out": self.percentiles(self.decode[:n]),
            "inference": self.percentiles(self.inference[:n]),
        }
