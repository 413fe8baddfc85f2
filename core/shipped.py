"""Where the shipped model lives: ``models/qnav-default.onnx`` of the working directory or of the source tree."""

from __future__ import annotations

from pathlib import Path

SHIPPED_MODEL = Path("models") / "qnav-default.onnx"


def shipped_model_path() -> Path | None:
    """The shipped model: ./models/qnav-default.onnx, else the one in the source tree of this package."""
    for base in (Path.cwd(), Path(__file__).resolve().parents[1]):
        candidate = base / SHIPPED_MODEL
        if candidate.is_file():
            return candidate
    return None
