"""Telemetry logs (.tlog) and atomic file writes for the sim's ``--log DIR``.

A .tlog is pymavlink's format: for each MAVLink frame, an 8-byte big-endian UNIX timestamp in µs
followed by the raw frame. ``mavlogdump.py`` and ``mavutil.mavlink_connection(path)`` read it. The log is
written to a temporary file in the target folder and renamed into place when closed, so a reader never
sees a half-written log under the final name.
"""

from __future__ import annotations

import contextlib
import os
import struct
import tempfile
import threading
import time
from pathlib import Path

from qnav.core.errors import QnavError
from qnav.core.fileio import atomic_write_bytes, atomic_write_json

_TS = struct.Struct(">Q")


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


#: Mode of the files written here: what a plain ``open()`` would give (mkstemp alone gives 0600).
_FILE_MODE = 0o666 & ~_umask()


class LogError(QnavError):
    """A log folder or file that cannot be written."""


def prepare_log_dir(path: str | Path) -> Path:
    """Create the log folder (and parents); one-line error when that is impossible."""
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise LogError(f"cannot create log folder {p}: {exc.strerror or exc}") from None
    if not os.access(p, os.W_OK):
        raise LogError(f"log folder {p} is not writable")
    return p


# One implementation of atomic writes for all of qnav (re-exported here for the sim's modules).
__all__ = ["atomic_write_bytes", "atomic_write_json"]


class TlogWriter:
    """Append frames with their wall-clock time; ``close()`` publishes the file under its final name."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        try:
            fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp", dir=self.path.parent)
        except OSError as exc:
            raise LogError(f"cannot create {self.path}: {exc.strerror or exc}") from None
        os.fchmod(fd, _FILE_MODE)
        self._tmp = Path(tmp)
        self._file = os.fdopen(fd, "wb", buffering=1 << 16)
        self._lock = threading.Lock()
        self.frames = 0

    def write(self, frame: bytes | bytearray, unix_time: float | None = None) -> None:
        t = time.time() if unix_time is None else unix_time
        with self._lock:
            if self._file is None:
                return
            self._file.write(_TS.pack(int(t * 1e6)))
            self._file.write(frame)
            self.frames += 1

    def write_many(self, frames: list[bytes], unix_time: float | None = None) -> None:
        t = time.time() if unix_time is None else unix_time
        stamp = _TS.pack(int(t * 1e6))
        with self._lock:
            if self._file is None:
                return
            for frame in frames:
                self._file.write(stamp)
                self._file.write(frame)
            self.frames += len(frames)

    def discard(self) -> None:
        """Drop the log (the run never started): remove the temporary file, publish nothing."""
        with self._lock:
            if self._file is None:
                return
            self._file.close()
            self._file = None
            with contextlib.suppress(OSError):
                os.unlink(self._tmp)

    def close(self) -> None:
        with self._lock:
            if self._file is None:
                return
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
            self._file = None
            os.replace(self._tmp, self.path)
