"""Atomic file writes, file hashes and the machine label: the one place for each (logs, checkpoints, models, reports).

Every file qnav writes goes to a temp file in the destination folder, is fsync'ed, then renamed over the
target, so a reader never sees a half-written file and a killed run leaves the previous version intact.
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import tempfile
from pathlib import Path

from qnav.core.errors import QnavError

_FILE_MODE = 0o644


class FileWriteError(QnavError):
    """A file could not be written."""


def file_sha256(path: str | Path) -> str:
    """sha256 of a file (hex): what ``sha256sum`` prints."""
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically: temp file in the same folder, fsync, rename."""
    p = Path(path)
    if not p.parent.is_dir():
        raise FileWriteError(f"cannot write {p}: folder {p.parent} does not exist")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    except OSError as exc:
        raise FileWriteError(f"cannot write {p}: {exc.strerror or exc}") from None
    try:
        os.fchmod(fd, _FILE_MODE)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, p)
    except OSError as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise FileWriteError(f"cannot write {p}: {exc.strerror or exc}") from None
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def atomic_write_json(path: str | Path, obj: object, indent: int | None = 1) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=indent, allow_nan=False, default=str) + "\n").encode())


def cpu_model() -> str:
    """The CPU's model name (from /proc/cpuinfo where there is one)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_description(load: bool = False) -> str:
    """CPU model, core count, OS and Python: the label every benchmark figure and model card carries.

    ``load`` appends the load average (benchmarks on a shared machine should say how shared it was).
    """
    text = f"{cpu_model()}, {os.cpu_count()} cores, {platform.system()} {platform.machine()}, " \
           f"Python {platform.python_version()}"
    if load and hasattr(os, "getloadavg"):
        text += ", load avg " + " ".join(f"{v:.2f}" for v in os.getloadavg())
    return text
