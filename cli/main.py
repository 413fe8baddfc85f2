"""The ``qnav`` command. Subcommands import their modules lazily so the runtime never pulls in torch."""

from __future__ import annotations

import os

# numpy's OpenBLAS threads busy-wait between calls and fight torch's threads for the 2 cores; qnav's own
# numpy work is small-matrix, so one BLAS thread is fastest. Must happen before numpy is imported.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import sys
from collections.abc import Callable, Sequence
from importlib import metadata

from qnav.core.errors import QnavError


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``qnav: error: ...``) and exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def qnav_version() -> str:
    try:
        return metadata.version("qnav")
    except metadata.PackageNotFoundError:  # running from a source tree without installing
        return "0+unknown"


def _cmd_version(args: argparse.Namespace) -> int:
    print(f"qnav {qnav_version()}")
    return 0


def _cmd_maps(args: argparse.Namespace) -> int:
    from qnav.core.maps import builtin_map_names, load_map

    names = [args.map] if args.map else builtin_map_names()
    for name in names:
        m = load_map(name)
        print(f"{m.name:10s} {m.width:g}x{m.height:g}  {m.n_polygons} polygons  hash {m.short_hash}  {m.description}")
    return 0


#: Registry of subcommands: name → (help, add-arguments, handler). Later modules extend it.
COMMANDS: dict[str, tuple[str, Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], int]]] = {
    "version": ("print the qnav version", lambda p: None, _cmd_version),
    "maps": ("list the built-in maps (or check one map file) with their content hashes",
             lambda p: p.add_argument("map", nargs="?", help="map name or path to validate"), _cmd_maps),
}


def _register_optional() -> None:
    """Subcommands living in other subpackages register themselves here (lazy, import-light)."""
    from qnav.cli import commands

    commands.register(COMMANDS)


def build_parser() -> argparse.ArgumentParser:
    _register_optional()
    parser = _Parser(prog="qnav", description="Real-time DQN path planning: train, export, simulate, run.")
    parser.add_argument("--version", action="version", version=f"qnav {qnav_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    for name, (help_text, add_args, handler) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        add_args(p)
        p.set_defaults(handler=handler)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.handler(args) or 0)
    except QnavError as exc:
        print(f"qnav {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"qnav {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `qnav eval ... | head`: the reader left; not an error of ours
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
