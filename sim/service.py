"""What the SITL vehicle and the perception component share: a MAVLink service loop in a thread.

A service owns its links, a tlog, a parameter table and the event loop (``run`` blocks; ``start``
runs it in a thread; ``stop`` ends it and writes the logs). Subclasses implement message handling and
the timed work.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from qnav.core.bounds import Bound
from qnav.core.errors import QnavError
from qnav.core.version import qnav_version
from qnav.link import protocol
from qnav.link.link import Incoming, MavlinkLink, Waker, wait_readable
from qnav.link.protocol import EventKind, mavlink
from qnav.link.tlog import TlogWriter, atomic_write_json, prepare_log_dir
from qnav.sim.bounds import SIM
from qnav.sim.notices import NoticeLimiter, printable


@dataclass
class Param:
    """One PARAM protocol entry: a writable one (with a ``setter``) takes only values inside its ``bound``."""

    name: str
    getter: Callable[[], float]
    setter: Callable[[float], None] | None = None
    doc: str = ""
    bound: Bound | None = None

    def __post_init__(self) -> None:
        if self.setter is not None and self.bound is None:
            raise ValueError(f"writable parameter {self.name} needs a bound")


def world_params(env) -> tuple[list[Param], list[Param]]:
    """The world's PARAM entries shared by the SITL vehicle and the perception component.

    Returns ``(head, tail)``: the seed, ball count and κ (writable) come first in both tables and the
    read-only world constants last, so each component keeps its parameter indices.
    """
    sc = env.scenario
    head = [
        Param("SIM_SEED", lambda: float(sc.seed), doc="world seed (read-only)"),
        Param("SIM_OBSTACLES", lambda: float(sc.obstacles), doc="dynamic balls (read-only)"),
        Param("SIM_KAPPA", lambda: env.kappa, env.set_kappa, "ball step length, px per step", SIM["kappa"]),
    ]
    tail = [
        Param("SIM_BALL_RADIUS", lambda: env.world.config.ball_radius, doc="ball radius px (read-only)"),
        Param("SIM_GOAL_RADIUS", lambda: env.goal_radius, doc="goal radius px (read-only)"),
        Param("SIM_D_MAX", lambda: env.world.config.d_max, doc="range sensor maximum px (read-only)"),
        Param("SIM_SCALE", lambda: env.frame.scale, doc="metres per px (read-only)"),
    ]
    return head, tail


class ParamTable:
    """The PARAM protocol over a fixed list of :class:`Param` (all MAV_PARAM_TYPE_REAL32, C-cast)."""

    def __init__(self, params: Sequence[Param]):
        self.params = list(params)
        self._by_name = {p.name: i for i, p in enumerate(self.params)}

    def value_msg(self, mav, index: int):
        p = self.params[index]
        return mav.param_value_encode(
            p.name.encode(), float(p.getter()), mavlink.MAV_PARAM_TYPE_REAL32, len(self.params), index
        )

    def index_of(self, name: str | bytes) -> int | None:
        if isinstance(name, bytes):
            name = name.decode(errors="replace")
        return self._by_name.get(name.rstrip("\x00"))

    def set(self, index: int, value: float) -> str | None:
        p = self.params[index]
        if p.setter is None or p.bound is None:
            return "read-only"
        if not p.bound.contains(value):  # short: it goes into a 50-character STATUSTEXT, without the value
            return "not finite" if not math.isfinite(value) else f"range {p.bound.interval}"
        try:
            p.setter(p.bound.check(value))
        except QnavError as exc:
            return str(exc)
        return None

    def as_dict(self) -> dict[str, float]:
        return {p.name: float(p.getter()) for p in self.params}


class SimService:
    """Base of the MAVLink services: threading, logs, params, STATUSTEXT, command acknowledgement."""

    kind = "service"

    def __init__(self, log_dir: str | Path | None, component_id: int, system_id: int = protocol.SYSTEM_ID):
        self.system_id = system_id
        self.component_id = component_id
        self.log_dir = prepare_log_dir(log_dir) if log_dir is not None else None
        stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
        self.log_base = f"qnav-{self.kind}-{stamp}"
        self.tlog_path = self.log_dir / f"{self.log_base}.tlog" if self.log_dir else None
        self.summary_path = self.log_dir / f"{self.log_base}.json" if self.log_dir else None
        self.tlog = TlogWriter(self.tlog_path) if self.tlog_path else None
        self.links: list[MavlinkLink] = []
        self.waker = Waker()
        self.lock = threading.RLock()
        self.params = ParamTable([])
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False
        self.error: BaseException | None = None
        self.notices = NoticeLimiter()
        self.commands_acked = 0
        self.handler_errors = 0
        self.first_handler_error: str | None = None
        self.started = threading.Event()

    # --------------------------------------------------------------------------------- lifetime
    def start(self) -> SimService:
        """Run the service loop in a background thread; returns self."""
        if self._thread is not None:
            raise RuntimeError("already started")
        self._thread = threading.Thread(target=self._thread_main, name=f"qnav-{self.kind}", daemon=True)
        self._thread.start()
        self.started.wait(10.0)
        return self

    def _thread_main(self) -> None:
        try:
            self.run()
        except BaseException as exc:  # reported by stop()
            self.error = exc

    def run(self) -> None:
        """Serve until :meth:`request_stop`; closes links and writes the logs on the way out."""
        try:
            self._on_start()
            self.started.set()
            while not self._stop.is_set():
                now = time.monotonic()
                timeout = max(0.0, min(self._next_wakeup(now) - now, 0.5))
                ready = wait_readable(self.links, timeout, self.waker)
                for link, sock in ready:
                    for incoming in link.receive(sock):
                        with self.lock:
                            self._handle_safely(incoming)
                with self.lock:
                    self._timers(time.monotonic())
        finally:
            self.started.set()
            self.close()

    def _handle_safely(self, incoming: Incoming) -> None:
        """A message that trips a handler must not take the service down: count it, keep serving. The notices
        the handler sent are out when it returns: their kinds' intervals run from then."""
        try:
            self._handle(incoming)
        except Exception as exc:
            self.handler_errors += 1
            if self.first_handler_error is None:
                self.first_handler_error = f"{incoming.msg.get_type()}: {type(exc).__name__}: {exc}"
        finally:
            self.notices.settle()

    def request_stop(self) -> None:
        self._stop.set()
        self.waker.wake()

    def stop(self, timeout: float = 10.0) -> None:
        """Stop the thread (if any), close, write logs; re-raises an error of the loop."""
        self.request_stop()
        if self._thread is not None:
            self._thread.join(timeout)
        self.close()
        if self.error is not None:
            err, self.error = self.error, None
            raise err

    def __enter__(self) -> SimService:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def close(self) -> None:
        with self.lock:
            if self._closed:
                return
            self._closed = True
            for link in self.links:
                link.close()
            if self.tlog is not None:
                self.tlog.close()
            if self.summary_path is not None:
                atomic_write_json(self.summary_path, self.summary())
            self.waker.close()

    # ------------------------------------------------------------------------------- subclass API
    def _on_start(self) -> None:
        """First work in the loop thread."""

    def _next_wakeup(self, now: float) -> float:
        return now + 0.5

    def _timers(self, now: float) -> None:
        """Timed work after each poll."""

    def _handle(self, incoming: Incoming) -> None:
        raise NotImplementedError

    def summary(self) -> dict:
        return {}

    def farewell(self) -> str:
        """Last line printed by ``qnav sim``."""
        logs = f"; logs: {self.tlog_path}, {self.summary_path}" if self.log_dir else ""
        return f"qnav {self.kind}: stopped{logs}"

    # ----------------------------------------------------------------------------------- helpers
    def statustext(self, mav, kind: EventKind, detail: str = ""):
        return mav.statustext_encode(
            protocol.EVENT_SEVERITY[kind], protocol.event_text(kind, detail).encode()
        )

    def notice_due(self, kind: str) -> bool:
        """Whether a rejection notice of ``kind`` may be sent now: the one rate limit of every refusal
        (:mod:`qnav.sim.notices`; a kind is a fixed label, never a text carrying a peer's values). Only a
        handler asks (:meth:`_handle_safely` settles its notices after it)."""
        return self.notices.due(kind)

    def command_ack(self, mav, incoming: Incoming, command: int, result: int):
        self.commands_acked += 1
        return mav.command_ack_encode(
            command, result, 0, 0, incoming.msg.get_srcSystem(), incoming.msg.get_srcComponent()
        )

    def autopilot_version(self, mav, map_hash: str | None):
        """AUTOPILOT_VERSION: capabilities, qnav's version, uid "QNAV" and, in uid2, the map tag of
        ``map_hash`` (:func:`qnav.link.protocol.encode_map_uid2`; zeros for None)."""
        parts = [int(p) if p.isdigit() else 0 for p in qnav_version().split("+")[0].split(".")[:3]]
        parts += [0] * (3 - len(parts))
        sw = (parts[0] << 24) | (parts[1] << 16) | (parts[2] << 8) | 0xFF  # FIRMWARE_VERSION_TYPE_OFFICIAL
        uid2 = protocol.encode_map_uid2(map_hash) if map_hash is not None else bytes(protocol.UID2_LEN)
        return mav.autopilot_version_encode(
            protocol.CAPABILITIES, sw, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x514E4156, list(uid2)  # "QNAV"
        )

    def param_reply(self, link: MavlinkLink, incoming: Incoming) -> list:
        """Answer PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET addressed to this component."""
        msg = incoming.msg
        mav = link.encoder
        kind = msg.get_type()
        if kind == "PARAM_REQUEST_LIST":
            return [self.params.value_msg(mav, i) for i in range(len(self.params.params))]
        if kind == "PARAM_REQUEST_READ":
            idx = msg.param_index if 0 <= msg.param_index < len(self.params.params) else None
            if msg.param_index < 0:
                idx = self.params.index_of(msg.param_id)
            return [] if idx is None else [self.params.value_msg(mav, idx)]
        if kind == "PARAM_SET":
            idx = self.params.index_of(msg.param_id)
            name = (
                msg.param_id.decode(errors="replace")
                if isinstance(msg.param_id, bytes)
                else str(msg.param_id)
            )
            if idx is None:
                if not self.notice_due("param unknown"):
                    return []
                return [self.statustext(mav, EventKind.REJECTED, f"param {printable(name.rstrip(chr(0)))} unknown")]
            problem = self.params.set(idx, float(msg.param_value))
            out = []
            if problem is not None and self.notice_due(f"param {self.params.params[idx].name} refused"):
                out.append(
                    self.statustext(
                        mav, EventKind.REJECTED, f"param {self.params.params[idx].name}: {problem}"
                    )
                )
            out.append(self.params.value_msg(mav, idx))
            return out
        return []


def finite_number(value: float) -> bool:
    return isinstance(value, int | float) and math.isfinite(value)
