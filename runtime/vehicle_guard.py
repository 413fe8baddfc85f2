"""The vehicle guard: the planner's choice checked against the vehicle's predicted path (docs/vehicle.md).

The network plans for the paper's point robot, which jumps 3 m in any of eight directions; a rover lags its
carrot and turns on a radius. The guard keeps the network's preferences and adds what it cannot know: each
report it predicts, with the fitted motion model (:mod:`qnav.core.kinematics`), where the vehicle goes if it
keeps chasing a candidate carrot for the next ``horizon_reports`` reports, and takes the network's best
candidate whose predicted path keeps clear of every obstacle.

**Candidates**, in the order they are tried: for each of the 8 directions, best Q first, a carrot at each of
``carrot_lengths_px`` (by default the network's own step B), then the *brake* (a carrot a hair straight
ahead: inside any autopilot's waypoint radius). Every candidate's carrot is re-aimed at every predicted
report (position + offset), as the runtime re-aims it.

**Safe**, in tiers: the first moving candidate whose predicted path keeps ``margin_px`` from the polygons and
walls and ``ball_margin_px`` from the balls' edges; else the first that keeps each tier of
:data:`FALLBACK_TIERS`; only then the brake, tier by tier (never at rest: a car that cannot reverse would stand
there for good); else the first candidate clear for ``escape_reports``; else the one whose path keeps the most
clearance. Balls are where the state says they are (they move only as the vehicle travels, once per B: the
ball margin covers one ball step).

:meth:`VehicleGuard.choose` serves N vehicles at once (the rover world's evaluation); :meth:`choose_one`
the runtime's one vehicle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from qnav.core import model, native
from qnav.core.clearance_field import ClearanceField
from qnav.core.kinematics import PxParams, RoverParams, RoverState, follow_step, follow_step_one
from qnav.core.state import N_OBSTACLE_SLOTS, NATIVE_LAYOUT, OBSTACLES

#: The tiers tried after the configured margins: (static px, ball px) clearances, the last one any path that
#: is predicted not to touch.
FALLBACK_TIERS: tuple[tuple[float, float], ...] = ((2.0, 0.0), (0.5, 0.5))
#: The brake's carrot: this far (px) straight ahead, re-aimed every report — inside any autopilot's waypoint
#: radius, so the autopilot stops, and along the heading, so the motion model brakes without turning.
BRAKE_AHEAD_PX = 0.01
#: At or below this speed (px/s) the vehicle is at rest: the brake is then no candidate but the last resort.
REST_SPEED_PX = 1.0
#: The last tier, for a vehicle that no full-horizon path gets out of (stopped facing an obstacle): the first
#: candidate whose first ``escape_reports`` keep this clearance (px) from everything.
ESCAPE_CLEARANCE_PX = 0.5


@dataclass(frozen=True)
class VehicleGuardConfig:
    """How far ahead and how wide the guard looks."""

    margin_px: float = 5.0
    """Clearance (px) a candidate's predicted path keeps from polygons and walls: 0.5 m, the fitted model's
    error over the horizon and a rover's half width."""
    ball_margin_px: float = 5.0
    """Clearance (px) from a ball's edge: one ball step at κ = 5."""
    horizon_reports: int = 20
    """Reports (0.1 s each) a candidate is followed for."""
    report_period_s: float = 0.1
    """Seconds per report."""
    substeps: int = 2
    """Motion-model steps per predicted report."""
    escape_reports: int = 5
    """The escape tier's horizon (reports): where no candidate is clear over the full horizon."""
    carrot_lengths_px: tuple[float, ...] = (model.B_GAIN,)
    """Carrot distances tried per direction, first preferred: the network's B, the carrots the parameter sets
    were fitted on (a nearer carrot does not slow ArduPilot's Rover down: it holds its speed towards a target
    re-aimed every report)."""

    def validate(self) -> None:
        numbers = (self.margin_px, self.ball_margin_px, self.report_period_s, *self.carrot_lengths_px)
        if not all(isinstance(v, int | float) and math.isfinite(v) for v in numbers):
            raise ValueError("vehicle guard: margins, period and carrot lengths must be finite numbers")
        if self.margin_px < 0 or self.ball_margin_px < 0 or self.report_period_s <= 0:
            raise ValueError("vehicle guard: margins must be ≥ 0 and the report period > 0")
        if not self.carrot_lengths_px or min(self.carrot_lengths_px) <= 0:
            raise ValueError("vehicle guard: carrot lengths must be positive")
        if not (self.horizon_reports >= 1 and self.substeps >= 1 and 1 <= self.escape_reports <= self.horizon_reports):
            raise ValueError("vehicle guard: horizon and substeps must be ≥ 1, the escape horizon within the horizon")


class VehicleGuard:
    """The guard of a rover with parameters ``params`` on the map whose field is ``field``."""

    def __init__(self, field: ClearanceField, params: RoverParams, config: VehicleGuardConfig | None = None,
                 scale: float = 0.1):
        self.config = config or VehicleGuardConfig()
        self.config.validate()
        params.validate()
        self.field, self.params, self.px = field, params, PxParams.of(params, scale)
        c = self.config
        self.tiers = ((c.margin_px, c.ball_margin_px), *FALLBACK_TIERS)
        #: The tiers in the order they are tried: the moving candidates through every tier, then the brake
        #: (braking in front of an obstacle leaves a car that cannot reverse where it can only stand).
        self.order = tuple((m, b, brake) for brake in (False, True) for m, b in self.tiers)
        self.n_candidates = model.N_ACTIONS * len(c.carrot_lengths_px) + 1
        #: The last choice's kind per vehicle: the candidate's index (n_candidates − 1: the brake).
        self.last_index = np.zeros(0, dtype=np.int64)
        self.one = VehicleGuardOne(self)

    def candidates(self, q: np.ndarray, psi: np.ndarray) -> np.ndarray:
        """Carrot offsets (N, K, 2) px from the vehicle, in the order they are tried."""
        n = len(q)
        order = np.argsort(-np.asarray(q, dtype=np.float64), axis=1, kind="stable")
        dirs = model.ACTIONS[order]  # (N, 8, 2)
        ahead = np.stack([np.cos(psi), np.sin(psi)], axis=1) * BRAKE_AHEAD_PX
        offsets = np.stack([length * dirs for length in self.config.carrot_lengths_px], axis=2)
        return np.concatenate([offsets.reshape(n, -1, 2), ahead[:, None, :]], axis=1)

    def predict(self, vehicle: RoverState, offsets: np.ndarray) -> np.ndarray:
        """Predicted positions (N, K, horizon, 2) of each vehicle chasing each candidate."""
        n, k = offsets.shape[:2]
        c = self.config
        s = RoverState(np.repeat(vehicle.pos, k, 0), np.repeat(vehicle.psi, k), np.repeat(vehicle.v, k),
                       np.repeat(vehicle.w, k))
        flat = offsets.reshape(-1, 2)
        dt = c.report_period_s / c.substeps
        out = np.empty((n * k, c.horizon_reports, 2))
        for r in range(c.horizon_reports):
            carrot = s.pos + flat
            for _ in range(c.substeps):
                follow_step(s, carrot, self.px, dt)
            out[:, r] = s.pos
        return out.reshape(n, k, c.horizon_reports, 2)

    def choose(self, q: np.ndarray, states: np.ndarray, vehicle: RoverState) -> np.ndarray:
        """The carrots (N, 2) px of N vehicles; :attr:`last_index` says which candidate each took."""
        n = len(q)
        offsets = self.candidates(q, vehicle.psi)
        path = self.predict(vehicle, offsets)
        field = self.field.at(path)  # (N, K, H)
        balls = np.asarray(states, dtype=np.float64)[:, OBSTACLES].reshape(n, N_OBSTACLE_SLOTS, 1, 1, 2)
        ball = np.sqrt(((path[:, None] - balls) ** 2).sum(-1)).min(axis=1) - model.BALL_RADIUS  # (N, K, H)
        static, gap = field.min(axis=2), ball.min(axis=2)
        e = self.config.escape_reports
        escape = np.minimum(field[:, :, :e].min(axis=2), ball[:, :, :e].min(axis=2))
        index = np.full(n, -1, dtype=np.int64)
        resting = vehicle.v <= REST_SPEED_PX  # a vehicle at rest that "brakes" stands still for good
        for static_margin, ball_margin, brake in self.order:
            safe = (static >= static_margin) & (gap >= ball_margin)
            if brake:
                safe[:, :-1] = False
                safe[:, -1] &= ~resting
            else:
                safe[:, -1] = False
            first = np.where(safe.any(axis=1), safe.argmax(axis=1), -1)
            index = np.where(index >= 0, index, first)
        safe = escape >= ESCAPE_CLEARANCE_PX
        safe[:, -1] &= ~resting
        index = np.where(index >= 0, index, np.where(safe.any(axis=1), safe.argmax(axis=1), -1))
        index = np.where(index >= 0, index, np.minimum(static, gap).argmax(axis=1))
        self.last_index = index
        return vehicle.pos + offsets[np.arange(n), index]

    def choose_one(self, q, state, x: float, y: float, psi: float, v: float, w: float) -> tuple[float, float, int]:
        """The carrot (x, y) px and the candidate's index of one vehicle at (x, y) px with heading ``psi``, speed
        ``v`` px/s and yaw rate ``w``: :meth:`choose`'s answer, in plain floats, predicting a candidate only when
        the ones before it failed (:data:`VehicleGuardOne`: compiled where it is built, else
        :class:`VehicleGuardPy`)."""
        return self.one.choose(q, state, x, y, psi, v, w)


class VehicleGuardPy:
    """One vehicle's :meth:`VehicleGuard.choose`, candidate by candidate (the reference of the compiled one)."""

    def __init__(self, guard: VehicleGuard):
        c, p = guard.config, guard.px
        self.px, self.field = p, guard.field
        self.lengths = tuple(float(v) for v in c.carrot_lengths_px)
        self.horizon, self.substeps, self.escape = int(c.horizon_reports), int(c.substeps), int(c.escape_reports)
        self.dt = c.report_period_s / c.substeps
        self.order = guard.order
        self.brake_ahead = BRAKE_AHEAD_PX
        self.actions = [(float(a), float(b)) for a, b in model.ACTIONS]

    def clearances(self, x, y, psi, v, w, ox, oy, balls) -> tuple[float, float, float]:
        """(static, ball, escape) least clearances (px) of the path chasing offset (ox, oy), re-aimed every
        report; escape: the least of both over the first ``escape_reports``."""
        p, dt, at_xy = self.px, self.dt, self.field.at_xy
        static = gap = escape = math.inf
        for r in range(self.horizon):
            if r == self.escape:
                escape = min(static, gap)
            cx, cy = x + ox, y + oy
            for _ in range(self.substeps):
                x, y, psi, v, w = follow_step_one(x, y, psi, v, w, cx, cy, p, dt)
            static = min(static, at_xy(x, y))
            for px_, py_ in balls:
                dx, dy = x - px_, y - py_
                gap = min(gap, math.sqrt(dx * dx + dy * dy) - model.BALL_RADIUS)
        if self.escape == self.horizon:
            escape = min(static, gap)
        return static, gap, escape

    def choose(self, q, state, x, y, psi, v, w) -> tuple[float, float, int]:
        qs = [float(q[a]) for a in range(model.N_ACTIONS)]
        order = sorted(range(model.N_ACTIONS), key=lambda a: -qs[a])  # stable: ties by the lower index
        offsets = [(length * self.actions[a][0], length * self.actions[a][1]) for a in order for length in self.lengths]
        offsets.append((math.cos(psi) * self.brake_ahead, math.sin(psi) * self.brake_ahead))
        o = OBSTACLES.start
        balls = [(float(state[o + 2 * j]), float(state[o + 2 * j + 1])) for j in range(N_OBSTACLE_SLOTS)]
        known: list[tuple[float, float, float]] = []
        brake = len(offsets) - 1
        resting = v <= REST_SPEED_PX
        for static_margin, ball_margin, braking in self.order:
            if braking:
                if resting:
                    continue
                if len(known) == brake:
                    known.append(self.clearances(x, y, psi, v, w, *offsets[brake], balls))
                if known[brake][0] >= static_margin and known[brake][1] >= ball_margin:
                    return x + offsets[brake][0], y + offsets[brake][1], brake
                continue
            for k in range(brake):
                if k == len(known):
                    known.append(self.clearances(x, y, psi, v, w, *offsets[k], balls))
                static, gap, _ = known[k]
                if static >= static_margin and gap >= ball_margin:
                    return x + offsets[k][0], y + offsets[k][1], k
        if len(known) == brake:
            known.append(self.clearances(x, y, psi, v, w, *offsets[brake], balls))
        for k, (ox, oy) in enumerate(offsets):
            if known[k][2] >= ESCAPE_CLEARANCE_PX and not (resting and k == brake):
                return x + ox, y + oy, k
        best = max(range(len(offsets)), key=lambda k: (min(known[k][:2]), -k))
        ox, oy = offsets[best]
        return x + ox, y + oy, best


class VehicleGuardNative:
    """:class:`VehicleGuardPy` on the compiled core (runtime/_vehicle_guard.c): the same choices."""

    def __init__(self, guard: VehicleGuard):
        c, p, f = guard.config, guard.px, guard.field
        px = (p.max_speed, p.accel, p.decel, p.speed_tau_s, p.max_yaw_rate, p.max_lat_accel, p.min_turn_radius,
              p.yaw_tau_s, p.lookahead_min, p.stop_radius, p.turn_speed_frac)
        self.core = NATIVE.VehicleGuardCore(
            px, np.ascontiguousarray(f.values, dtype=np.float64), f.nx, f.ny, f.cell, f.width, f.height,
            tuple(float(v) for v in c.carrot_lengths_px), int(c.horizon_reports), int(c.substeps),
            int(c.escape_reports), c.report_period_s / c.substeps,
            tuple((float(m), float(b), float(brake)) for m, b, brake in guard.order), BRAKE_AHEAD_PX,
            tuple(float(v) for v in model.ACTIONS.reshape(-1)), float(model.BALL_RADIUS), ESCAPE_CLEARANCE_PX,
            REST_SPEED_PX)
        self.choose = self.core.choose


#: The runtime's compiled module, or None (then :class:`VehicleGuardPy` runs).
NATIVE = native.load("qnav.runtime._native", expect=NATIVE_LAYOUT)
#: One vehicle's choice: compiled where it is built, else the Python twin.
VehicleGuardOne = VehicleGuardNative if NATIVE is not None and hasattr(NATIVE, "VehicleGuardCore") else VehicleGuardPy


def vehicle_guard_of(options, meta) -> VehicleGuard | None:
    """The runtime's vehicle guard from its options (``vehicle_guard``, ``vehicle_speed_ms``, ``map_spec``) and
    the model's metadata (its map, its B, its scale); None when the option is off. Errors are one line."""
    if options.vehicle_guard is None:
        return None
    from qnav.core.errors import QnavError
    from qnav.core.kinematics import load_rover_params
    from qnav.core.maps import builtin_map_names, load_map

    params = load_rover_params(options.vehicle_guard)
    if options.vehicle_speed_ms is not None:
        params = params.with_speed(options.vehicle_speed_ms)
    spec = options.map_spec
    if spec is None:
        if meta.map_name not in builtin_map_names():
            raise QnavError(f"--vehicle-guard needs the model's map {meta.map_name!r}: pass it with --map FILE")
        spec = meta.map_name
    world_map = load_map(spec)
    if world_map.hash != meta.map_hash:
        raise QnavError(f"--vehicle-guard: map {spec!r} is not the model's map {meta.map_name!r}")
    return VehicleGuard(ClearanceField(world_map), params, scale=meta.px_to_m)


def vehicle_guard_summary(stepper) -> dict | None:
    """The run summary's ``vehicle_guard``: the rover set, the guard's settings, the steps it moved the carrot."""
    guard = stepper.vehicle_guard
    if guard is None:
        return None
    from dataclasses import asdict

    return {"rover": guard.params.as_dict(), **asdict(guard.config), "overridden_steps": stepper.guard_overrides}
