"""The compiled step path, ``qnav.core._hotpath`` from ``core/_hotpath.c``; everything else is in pyproject.toml.

The SHA-256 of the C source is compiled in (``_hotpath.SOURCE_SHA256``): a checkout can tell a stale build
from its source (qnav.core.state refuses one), and the tables' code identity names the source, not the
compiler's bytes, so two nodes with the same source count as the same code. Floating-point contraction is
off (no fused multiply-add), so that the C doubles round as numpy's do on every CPU.
"""

import hashlib
from pathlib import Path

from setuptools import Extension, setup

SOURCE = Path(__file__).resolve().parent / "core" / "_hotpath.c"
SOURCE_SHA256 = hashlib.sha256(SOURCE.read_bytes()).hexdigest()

setup(
    ext_modules=[
        Extension(
            "qnav.core._hotpath",
            sources=["core/_hotpath.c"],
            extra_compile_args=["-O2", "-ffp-contract=off"],
            define_macros=[("QNAV_SOURCE_SHA256", f'"{SOURCE_SHA256}"')],
        )
    ]
)
