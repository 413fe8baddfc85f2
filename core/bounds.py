"""Declared ranges of qnav's numbers: one :class:`Bound` per value, one :class:`BoundTable` per room.

Every door a value comes in by — a command-line option, a config or scenario file, a ``PARAM_SET``, a
MAVLink field — checks it against the same :class:`Bound`, so no door accepts what another refuses. A bound
always requires a finite number: NaN and ±inf are refused at every door, with a one-line message that names
the option, the value and the range. Each room keeps the values it owns in its own table (``sim/bounds.py``,
``runtime/bounds.py``, ...); the values two rooms share are in :data:`CORE` here. docs/bounds.md lists them
all (generated from the tables, ``python -m qnav.cli.bounds``).
"""

from __future__ import annotations

import argparse
import math
import numbers
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass

from qnav.core.errors import QnavError

#: Largest arena side (px) a map may have, and so the range of any map coordinate.
MAX_ARENA_PX = 100_000.0
#: Largest LOCAL_NED offset (m) of a map: MAVLink carries positions as float32, whose step at 100 km is
#: 8 mm (under 0.1 px at the default 0.1 m/px); further out the frame would lose the map's resolution.
MAX_NED_OFFSET_M = 100_000.0
#: Longest time-out of any kind (s), about 11.6 days: "never" for every loop in qnav, still a number that
#: deadline arithmetic on the monotonic clock keeps exact to the microsecond.
MAX_TIMEOUT_S = 1e6


class BoundError(QnavError):
    """A number outside its declared range (or not a finite number at all)."""


def _is_number(value: object) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _integer_text(n: int) -> str:
    """An integer as a range writes it: large round ones as powers (``2^64-1``, ``10^9``)."""
    if abs(n) < 10**6:
        return str(n)
    for k in range(20, 129):
        if n == 2**k - 1:
            return f"2^{k}-1"
        if n == 2**k:
            return f"2^{k}"
    for k in range(6, 40):
        if n == 10**k:
            return f"10^{k}"
    return str(n)


@dataclass(frozen=True)
class Bound:
    """The range of one value: finite, ``lo`` ≤ (or <) value ≤ (or <) ``hi``; an integer if ``integer``."""

    name: str
    lo: float
    hi: float
    unit: str = ""
    doc: str = ""
    integer: bool = False
    lo_open: bool = False
    hi_open: bool = False
    #: Where the value comes in (options, config keys, parameters, fields): the docs table's last column.
    doors: str = ""

    def _text(self, v: float) -> str:
        if not self.integer:
            return f"{v:g}"
        return _integer_text(int(v))

    @property
    def interval(self) -> str:
        """The range as the docs and messages write it: ``[0, 30]``, ``(0, 1000]``, ``1..255``."""
        if self.integer:
            return f"{self._text(self.lo)}..{self._text(self.hi)}"
        left, right = "(" if self.lo_open else "[", ")" if self.hi_open else "]"
        return f"{left}{self._text(self.lo)}, {self._text(self.hi)}{right}"

    def describe(self) -> str:
        """``an integer in 1..255`` / ``a finite number in [0, 30] px per step``."""
        kind = "an integer in" if self.integer else "a finite number in"
        return f"{kind} {self.interval}" + (f" {self.unit}" if self.unit else "")

    def contains(self, value: object) -> bool:
        """True when ``value`` is a number inside the range (an integer bound takes integral floats)."""
        if not _is_number(value):
            return False
        if isinstance(value, numbers.Integral):
            v: float | int = int(value)  # exact: an integer too large for a float is compared as it is
        else:
            v = float(value)  # type: ignore[arg-type]
            if not math.isfinite(v) or (self.integer and not v.is_integer()):
                return False
        above = v > self.lo if self.lo_open else v >= self.lo
        below = v < self.hi if self.hi_open else v <= self.hi
        return above and below

    def problem(self, value: object) -> str | None:
        """None when ``value`` is inside the range, else ``must be <range>, got <value>``."""
        return None if self.contains(value) else f"must be {self.describe()}, got {value!r}"

    def check(self, value: object, label: str | None = None, error: type[QnavError] = BoundError):
        """``value`` (an int for an integer bound, else a float) if it is inside the range, else a one-line
        ``error`` (the door's own :class:`QnavError`) naming ``label`` (default: the bound's name), the value and
        the range."""
        problem = self.problem(value)
        if problem is not None:
            raise error(f"{label or self.name} {problem}")
        return int(value) if self.integer else float(value)  # type: ignore[arg-type]

    def parse(self, text: str):
        """A command-line word as a value inside the range (for argparse's ``type=``; a bad word is argparse's
        one-line error)."""
        try:
            value: float | int = int(text) if self.integer else float(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"must be {self.describe()}, got {text!r}") from None
        if not self.contains(value):
            raise argparse.ArgumentTypeError(f"must be {self.describe()}, got {text!r}")
        return value


class BoundTable:
    """The bounds of one room, by name."""

    def __init__(self, room: str, bounds: Iterable[Bound]):
        self.room = room
        self._by_name: dict[str, Bound] = {}
        for b in bounds:
            if b.name in self._by_name:
                raise ValueError(f"bound {b.name!r} declared twice in {room}")
            if not (math.isfinite(b.lo) and math.isfinite(b.hi) and b.lo <= b.hi):
                raise ValueError(f"bound {b.name!r}: the range must be finite and ordered")
            self._by_name[b.name] = b

    def __getitem__(self, name: str) -> Bound:
        return self._by_name[name]

    def __contains__(self, name: object) -> bool:
        return name in self._by_name

    def __iter__(self) -> Iterator[Bound]:
        return iter(self._by_name.values())

    def check(self, name: str, value: object, label: str | None = None, error: type[QnavError] = BoundError):
        """The value if it is inside bound ``name``'s range, else a one-line ``error`` (:meth:`Bound.check`)."""
        return self._by_name[name].check(value, label, error)

    def arg(self, name: str) -> Callable[[str], float | int]:
        """argparse ``type=`` for bound ``name``."""
        bound = self._by_name[name]

        def parse(text: str) -> float | int:
            return bound.parse(text)

        parse.__name__ = name
        return parse


def markdown_table(tables: Iterable[BoundTable]) -> str:
    """Every bound of ``tables`` as one markdown table (docs/bounds.md)."""
    lines = ["| room | value | range | unit | what | doors |", "|---|---|---|---|---|---|"]
    for table in tables:
        for b in table:
            lines.append(f"| {table.room} | `{b.name}` | {b.interval} | {b.unit} | {b.doc} | {b.doors} |")
    return "\n".join(lines) + "\n"


#: The values more than one room takes in.
CORE = BoundTable("core", [
    Bound("seed", 0, 2**64 - 1, "", "seed of a world, an episode stream or a training run", integer=True,
          doors="`--seed` of sim, eval, train, distill, demo, plot, bench tables, bench autopilot; config and "
                "scenario key `seed`"),
    Bound("system_id", 1, 255, "", "MAVLink system id", integer=True,
          doors="`qnav run --sysid`, `qnav sim --vehicle-sysid`"),
    Bound("signing_link_id", 0, 255, "", "MAVLink 2 signing link id of signed output", integer=True,
          doors="`--signing-link-id` of sim and run"),
    Bound("map_origin_ned_m", -MAX_NED_OFFSET_M, MAX_NED_OFFSET_M, "m",
          "LOCAL_NED north or east of the map's bottom-left corner",
          doors="`--map-origin-ned` of run and sim --perception"),
    Bound("arena_px", 0, MAX_ARENA_PX, "px", "a map's arena width or height", lo_open=True,
          doors="map file `arena`"),
    Bound("position_px", 0, MAX_ARENA_PX, "px", "a map coordinate (x or y) given by a user; also inside the map",
          doors="`qnav run --goal`, `qnav plot policy --goal`, scenario `start`, `goal`, `balls`, "
                "`goal_change.goal`"),
    Bound("scale_m_per_px", 0, 100.0, "m/px", "metres per map px", lo_open=True,
          doors="`SIM_SCALE` read by qnav run"),
    Bound("d_max_px", 0, MAX_ARENA_PX, "px", "range sensors' maximum reading d_max", lo_open=True,
          doors="`SIM_D_MAX` read by qnav run; the world's d_max"),
    Bound("goal_radius_px", 0, MAX_ARENA_PX, "px", "goal ball radius", lo_open=True,
          doors="`SIM_GOAL_RADIUS` read by qnav run; DEBUG_VECT `GOAL` z; the world's goal radius"),
    Bound("episodes", 1, 10**7, "", "evaluated episodes",
          integer=True, doors="`qnav eval --episodes`, `qnav card --episodes`, `qnav sweep --card-episodes`"),
    Bound("cruise_speed_ms", 0.1, 10.0, "m/s", "a rover's cruise speed (WP_SPEED, RO_SPEED_LIM)",
          doors="`bench autopilot --speed`, `--rover-speed` of sim and eval, `rover fit --speed`, "
                "`run --vehicle-speed`"),
])
