"""A car-like vehicle following a carrot: the motion model of the rover world (docs/vehicle.md).

The paper's robot jumps to ``q + B·a`` each step. A rover does not: its autopilot steers a car towards the
position target it was given (the runtime's *carrot*) with a limited speed, acceleration and turning radius,
so it lags the carrot, turns on a radius and cannot stop or turn on the spot. This module is that follower,
vectorised over N vehicles, in map px and seconds (map px: x East, y South; the heading ``psi`` is
``atan2(dy, dx)`` in px, so a rover facing north has ``psi = −π/2``).

One control step of length ``dt`` (:func:`follow_step`), for every vehicle at once:

1. **Speed command**: the cruise speed, reduced so the vehicle can still stop at the carrot
   (``√(2·decel·(dist − stop_radius))``) and corner on the pursuit arc within the lateral acceleration
   (``√(max_lat_accel / curvature)``, the curvature at most ``1 / min_turn_radius``), then scaled by the heading
   error (``cos α``, at least ``turn_speed_frac``); zero inside ``stop_radius`` (the autopilot's waypoint radius:
   it considers the target reached).
2. **Speed response**: a first-order lag of ``speed_tau_s`` towards the command, rate-limited by ``accel``
   and ``decel``.
3. **Steering**: pure pursuit onto the carrot, curvature ``2·sin α / max(dist, lookahead_min)`` (a carrot
   behind, ``|α| > 90°``, turns at the limit towards its side); the yaw rate is limited by ``max_yaw_rate``,
   by the lateral acceleration ``max_lat_accel / v`` and by the turning radius ``v / min_turn_radius`` (a car
   cannot turn standing still), and reached through a first-order lag of ``yaw_tau_s``.
4. **Motion**: heading and position integrate the yaw rate and speed (semi-implicit Euler).

The parameters of ArduPilot Rover and PX4's Ackermann rover are fitted to their recorded drives
(:mod:`qnav.sim.rover_fit`, docs/vehicle.md); every field is in SI units and converted to px once.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np
from qnav.core.errors import QnavError
from qnav.core.frames import DEFAULT_SCALE_M_PER_PX


class RoverParamsError(QnavError):
    """A rover parameter set is missing, unreadable or out of range."""


@dataclass(frozen=True)
class RoverParams:
    """A carrot-following rover, in SI units."""

    name: str = "rover"
    """What the set describes (``ardupilot``, ``px4`` or a user's name)."""
    max_speed: float = 2.0
    """Cruise speed limit (m/s): the autopilot's WP_SPEED / RO_SPEED_LIM."""
    accel: float = 1.0
    """Largest speed increase (m/s²)."""
    decel: float = 1.0
    """Largest speed decrease (m/s²); also the stopping profile towards the carrot."""
    speed_tau_s: float = 0.3
    """Time constant of the speed response (s)."""
    max_yaw_rate: float = 1.5
    """Largest yaw rate (rad/s)."""
    max_lat_accel: float = 3.0
    """Largest lateral acceleration (m/s²): the yaw rate is at most this / speed."""
    min_turn_radius: float = 1.0
    """Smallest turning radius (m): the yaw rate is at most speed / this."""
    yaw_tau_s: float = 0.2
    """Time constant of the yaw-rate response (s)."""
    lookahead_min: float = 1.0
    """Pure pursuit's shortest look-ahead (m): nearer carrots steer as if this far."""
    stop_radius: float = 0.5
    """Within this distance of the carrot the vehicle brakes to a stop (m): the waypoint radius."""
    turn_speed_frac: float = 0.3
    """The speed command's floor, as a fraction of cruise, when the carrot is far off the heading."""

    def validate(self) -> None:
        for f in fields(self):
            if f.name == "name":
                continue
            value = getattr(self, f.name)
            if not isinstance(value, int | float) or not math.isfinite(value) or value <= 0:
                raise RoverParamsError(f"rover parameter {f.name} must be a positive finite number, got {value!r}")
        if self.turn_speed_frac > 1:
            raise RoverParamsError(f"rover parameter turn_speed_frac must be ≤ 1, got {self.turn_speed_frac!r}")

    def as_dict(self) -> dict:
        return asdict(self)

    def with_speed(self, speed_ms: float) -> RoverParams:
        """The same vehicle with another cruise speed."""
        return replace(self, max_speed=float(speed_ms))


#: Fields a fit may change (every number of :class:`RoverParams`).
FIT_FIELDS: tuple[str, ...] = tuple(f.name for f in fields(RoverParams) if f.name != "name")

#: The shipped parameter sets (fitted: docs/vehicle.md), one JSON file per autopilot.
PARAMS_DIR = Path(__file__).resolve().parent / "vehicles"


def builtin_rover_names() -> list[str]:
    return sorted(p.stem for p in PARAMS_DIR.glob("*.json"))


def load_rover_params(name_or_path: str | Path) -> RoverParams:
    """A shipped parameter set by name (``ardupilot``, ``px4``) or a JSON file of :class:`RoverParams` fields."""
    text = str(name_or_path)
    path = PARAMS_DIR / f"{text}.json" if text in builtin_rover_names() else Path(text)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise RoverParamsError(
            f"rover parameters not found: {text} (built in: {', '.join(builtin_rover_names())}, or a JSON file)"
        ) from None
    except (OSError, ValueError) as exc:
        raise RoverParamsError(f"unreadable rover parameters {path}: {exc}") from None
    return rover_params_from(data, str(path))


def rover_of_options(dynamics: str, rover: str, speed_ms: float | None) -> RoverParams | None:
    """The rover of the ``--dynamics``, ``--rover`` and ``--rover-speed`` options (None for the point robot)."""
    if dynamics != "rover":
        if speed_ms is not None:
            raise RoverParamsError("--rover-speed needs --dynamics rover")
        return None
    params = load_rover_params(rover)
    if speed_ms is not None:
        params = params.with_speed(speed_ms)
        params.validate()
    return params


def rover_params_from(data: object, source: str = "rover parameters") -> RoverParams:
    if isinstance(data, dict) and isinstance(data.get("params"), dict):
        data = data["params"]  # a fit's output file: the parameters and how well they fit
    if not isinstance(data, dict):
        raise RoverParamsError(f"{source}: expected a JSON object of rover parameters")
    known = {f.name for f in fields(RoverParams)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise RoverParamsError(f"{source}: unknown rover parameter(s) {', '.join(unknown)}")
    try:
        params = RoverParams(**data)
    except TypeError as exc:
        raise RoverParamsError(f"{source}: {exc}") from None
    params.validate()
    return params


@dataclass(frozen=True)
class PxParams:
    """:class:`RoverParams` in map px and seconds (speeds px/s, accelerations px/s², lengths px)."""

    max_speed: float
    accel: float
    decel: float
    speed_tau_s: float
    max_yaw_rate: float
    max_lat_accel: float
    min_turn_radius: float
    yaw_tau_s: float
    lookahead_min: float
    stop_radius: float
    turn_speed_frac: float

    @classmethod
    def of(cls, p: RoverParams, scale: float = DEFAULT_SCALE_M_PER_PX) -> PxParams:
        k = 1.0 / scale
        return cls(
            max_speed=p.max_speed * k, accel=p.accel * k, decel=p.decel * k, speed_tau_s=p.speed_tau_s,
            max_yaw_rate=p.max_yaw_rate, max_lat_accel=p.max_lat_accel * k, min_turn_radius=p.min_turn_radius * k,
            yaw_tau_s=p.yaw_tau_s, lookahead_min=p.lookahead_min * k, stop_radius=p.stop_radius * k,
            turn_speed_frac=p.turn_speed_frac,
        )


@dataclass
class RoverState:
    """N vehicles: position (N, 2) px, heading psi (N,) rad, speed v (N,) px/s, yaw rate w (N,) rad/s."""

    pos: np.ndarray
    psi: np.ndarray
    v: np.ndarray
    w: np.ndarray

    @classmethod
    def at_rest(cls, pos: np.ndarray, psi: np.ndarray | float) -> RoverState:
        pos = np.array(pos, dtype=np.float64).reshape(-1, 2)
        n = len(pos)
        return cls(pos, np.broadcast_to(np.asarray(psi, dtype=np.float64), (n,)).copy(), np.zeros(n), np.zeros(n))

    def copy(self) -> RoverState:
        return RoverState(self.pos.copy(), self.psi.copy(), self.v.copy(), self.w.copy())

    def take(self, idx: np.ndarray) -> RoverState:
        return RoverState(self.pos[idx], self.psi[idx], self.v[idx], self.w[idx])

    def put(self, idx: np.ndarray, other: RoverState) -> None:
        self.pos[idx], self.psi[idx], self.v[idx], self.w[idx] = other.pos, other.psi, other.v, other.w


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to [−π, π)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def follow_step(s: RoverState, carrot: np.ndarray, p: PxParams, dt: float) -> None:
    """Advance every vehicle of ``s`` by ``dt`` s towards its carrot (N, 2) px, in place (module docstring)."""
    ex = carrot[:, 0] - s.pos[:, 0]
    ey = carrot[:, 1] - s.pos[:, 1]
    dist = np.hypot(ex, ey)
    alpha = wrap_angle(np.arctan2(ey, ex) - s.psi)
    cos_a = np.cos(alpha)
    # Pure pursuit; a carrot behind the vehicle (|α| > 90°) turns it at its limit, towards the side the
    # carrot is on (right, clockwise, on an exact tie), as a car's controller swings round.
    pursuit = 2.0 * np.sin(alpha) / np.maximum(dist, p.lookahead_min)
    curvature = np.where(cos_a < 0.0, np.where(alpha >= 0.0, 1e9, -1e9), pursuit)
    # Speed: stop at the carrot, corner within the lateral acceleration (on the arc the vehicle can drive),
    # slow down for a carrot off the heading.
    tightest = np.minimum(np.abs(curvature), 1.0 / p.min_turn_radius)
    corner = np.sqrt(p.max_lat_accel / np.maximum(tightest, 1e-12))
    brake = np.sqrt(2.0 * p.decel * np.maximum(dist - p.stop_radius, 0.0))
    v_cmd = np.minimum(np.minimum(p.max_speed, brake), corner) * np.maximum(p.turn_speed_frac, cos_a)
    v_cmd = np.where(dist > p.stop_radius, v_cmd, 0.0)
    dv = (v_cmd - s.v) * min(1.0, dt / p.speed_tau_s)
    s.v = np.clip(s.v + np.clip(dv, -p.decel * dt, p.accel * dt), 0.0, None)
    limit = np.minimum(
        np.minimum(p.max_yaw_rate, p.max_lat_accel / np.maximum(s.v, 1e-9)), s.v / p.min_turn_radius
    )
    w_cmd = np.clip(s.v * curvature, -limit, limit)
    s.w = s.w + (w_cmd - s.w) * min(1.0, dt / p.yaw_tau_s)
    s.w = np.clip(s.w, -limit, limit)
    s.psi = wrap_angle(s.psi + s.w * dt)
    s.pos = s.pos + (s.v * dt)[:, None] * np.stack([np.cos(s.psi), np.sin(s.psi)], axis=1)


def follow_step_one(x: float, y: float, psi: float, v: float, w: float, cx: float, cy: float, p: PxParams,
                    dt: float) -> tuple[float, float, float, float, float]:
    """:func:`follow_step` of one vehicle in plain floats: the new (x, y, psi, v, w)."""
    ex, ey = cx - x, cy - y
    dist = math.sqrt(ex * ex + ey * ey)  # (not math.hypot: the compiled twin's arithmetic, operation for operation)
    alpha = (math.atan2(ey, ex) - psi + math.pi) % (2.0 * math.pi) - math.pi
    cos_a = math.cos(alpha)
    if cos_a < 0.0:
        curvature = 1e9 if alpha >= 0.0 else -1e9
    else:
        curvature = 2.0 * math.sin(alpha) / max(dist, p.lookahead_min)
    tightest = min(abs(curvature), 1.0 / p.min_turn_radius)
    corner = math.sqrt(p.max_lat_accel / max(tightest, 1e-12))
    brake = math.sqrt(2.0 * p.decel * max(dist - p.stop_radius, 0.0))
    v_cmd = min(min(p.max_speed, brake), corner) * max(p.turn_speed_frac, cos_a) if dist > p.stop_radius else 0.0
    dv = (v_cmd - v) * min(1.0, dt / p.speed_tau_s)
    v = max(v + min(max(dv, -p.decel * dt), p.accel * dt), 0.0)
    limit = min(min(p.max_yaw_rate, p.max_lat_accel / max(v, 1e-9)), v / p.min_turn_radius)
    w_cmd = min(max(v * curvature, -limit), limit)
    w = w + (w_cmd - w) * min(1.0, dt / p.yaw_tau_s)
    w = min(max(w, -limit), limit)
    psi = (psi + w * dt + math.pi) % (2.0 * math.pi) - math.pi
    return x + v * dt * math.cos(psi), y + v * dt * math.sin(psi), psi, v, w


def follow(s: RoverState, carrot: np.ndarray, p: PxParams, duration_s: float, substeps: int) -> np.ndarray:
    """Follow the carrots for ``duration_s`` in ``substeps`` equal control steps; returns the travel (N,) px."""
    dt = duration_s / substeps
    travel = np.zeros(len(s.pos))
    for _ in range(substeps):
        before = s.pos
        follow_step(s, carrot, p, dt)
        travel += np.hypot(*(s.pos - before).T)
    return travel


#: NED yaw (clockwise from north) of a map px heading psi: yaw = psi + π/2.
def psi_to_yaw(psi: np.ndarray | float) -> np.ndarray:
    return wrap_angle(np.asarray(psi, dtype=np.float64) + math.pi / 2.0)


def yaw_to_psi(yaw: np.ndarray | float) -> np.ndarray:
    return wrap_angle(np.asarray(yaw, dtype=np.float64) - math.pi / 2.0)
