"""Where the shipped models live, in ``models/`` of the working directory or of the source tree.

The paper-sized model ``models/qnav-default.onnx`` (24-512-512-8, `make model`) and the distilled
deployment model ``models/qnav-distilled.onnx`` (`make distilled`, docs/model.md); :data:`SHIPPED_MODEL` is
the default of ``qnav run``, ``qnav demo`` and ``qnav bench latency``, the other one is passed by ``--model``.
"""

from __future__ import annotations

from pathlib import Path

#: The paper-sized model (the paper's 24-512-512-8 network) and the distilled one.
PAPER_MODEL = Path("models") / "qnav-default.onnx"
DISTILLED_MODEL = Path("models") / "qnav-distilled.onnx"
#: The default model: the distilled one, which met its bar against the paper-sized one (docs/model.md,
#: "Distillation"; docs/runtime.md, "Benchmarks").
SHIPPED_MODEL = DISTILLED_MODEL


def _find(relative: Path) -> Path | None:
    for base in (Path.cwd(), Path(__file__).resolve().parents[1]):
        candidate = base / relative
        if candidate.is_file():
            return candidate
    return None


def shipped_model_path() -> Path | None:
    """The default model (the distilled one), else the paper-sized one (./models, else the source tree's)."""
    return _find(SHIPPED_MODEL) or _find(PAPER_MODEL)


def paper_model_path() -> Path | None:
    """The paper-sized model, models/qnav-default.onnx (./models, else the source tree's)."""
    return _find(PAPER_MODEL)
