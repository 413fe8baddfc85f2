"""qnav's compiled paths, one optional module per room (docs/runtime.md, "Native code"); the rest is pyproject.toml.

Each module's source names and their SHA-256 (qnav.core.native.source_digest) are compiled in
(``SOURCE_FILES``, ``SOURCE_SHA256``): a checkout can tell a stale build from its sources (the loader then uses
the Python twins), and the tables' code identity names the sources, not the compiler's bytes, so two nodes
with the same sources count as the same code. The modules are optional: where they do not build (no C
compiler) qnav installs and runs on its Python twins. Floating-point contraction is off (no fused
multiply-add), so that the C doubles round as numpy's do on every CPU.
"""

import importlib.util
from pathlib import Path

from setuptools import Extension, setup

ROOT = Path(__file__).resolve().parent
#: module: (C files, headers), paths relative to the repository root; a header of a lower room may be
#: included from a higher one, never the reverse (tests/test_native.py).
NATIVE = {
    "qnav.core._native": (["core/_native.c"], ["core/_native.h"]),
    "qnav.link._native": (["link/_framing.c", "link/_fastdecode.c"],
                          ["link/_fastdecode.h", "link/_mavwire.h", "core/_native.h"]),
    "qnav.runtime._native": (["runtime/_step.c", "runtime/_loop_guard.c", "runtime/_vehicle_guard.c"],
                             ["runtime/_loop_guard.h", "runtime/_vehicle_guard.h", "link/_mavwire.h",
                              "core/_native.h"]),
}


def _source_digest():
    """qnav.core.native.source_digest, read from the source tree (qnav is not installed while it builds)."""
    spec = importlib.util.spec_from_file_location("_qnav_native_loader", ROOT / "core" / "native.py")
    loader = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(loader)
    return loader.source_digest


def _extension(name, sources, headers, digest):
    files = sources + headers
    return Extension(
        name,
        sources=sources,
        depends=headers,
        extra_compile_args=["-O2", "-ffp-contract=off"],
        define_macros=[("QNAV_SOURCE_SHA256", f'"{digest(ROOT, files)}"'),
                       ("QNAV_SOURCE_FILES", f'"{" ".join(files)}"')],
        optional=True,
    )


_digest = _source_digest()
setup(ext_modules=[_extension(name, sources, headers, _digest) for name, (sources, headers) in NATIVE.items()])
