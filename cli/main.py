"""The ``qnav`` command: a table of subcommands; only the one being run has its module imported.

``qnav --help`` imports no subcommand module at all; ``qnav run …`` imports the runtime's argument module
and nothing of training, planning or benchmarking (a test holds it to that). Each subcommand lives in the
room that owns it (:data:`SUBCOMMANDS`); what a handler needs from another room is handed to it here.
"""

from __future__ import annotations

import os

# numpy's OpenBLAS threads busy-wait between calls and fight torch's threads for the 2 cores; qnav's own
# numpy work is small-matrix, so one BLAS thread is fastest. Must happen before numpy is imported.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import importlib
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from qnav.core import native
from qnav.core.errors import QnavError
from qnav.core.version import qnav_version


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``qnav: error: ...``) and exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


@dataclass(frozen=True)
class Subcommand:
    """Where a subcommand lives: its module, the function adding its arguments and its handler."""

    help: str
    module: str
    add_arguments: str
    handler: str
    #: The extra this subcommand needs when its module cannot be imported.
    extra: str = "train"


SUBCOMMANDS: dict[str, Subcommand] = {
    "train": Subcommand("train a Dueling Double DQN planner", "qnav.train.cli", "add_train_arguments", "cmd_train"),
    "eval": Subcommand("evaluate a model (.pt or .onnx) on seeded episodes", "qnav.train.cli", "add_eval_arguments",
                       "cmd_eval"),
    "distill": Subcommand("distil a trained model into a small dueling network (the deployment model)",
                          "qnav.train.cli", "add_distill_arguments", "cmd_distill"),
    "sweep": Subcommand("train over seeds x config overrides (on Ray with --ray), a model card per run, the best "
                        "by held-out evaluation", "qnav.train.sweep", "add_sweep_arguments", "cmd_sweep"),
    "export": Subcommand("export a checkpoint to a verified, self-describing ONNX model", "qnav.export.cli",
                         "add_export_arguments", "cmd_export"),
    "card": Subcommand("build the shipped model (.pt, .onnx) and its model card from a training run",
                       "qnav.export.card", "add_card_arguments", "cmd_card"),
    "vehicle-card": Subcommand("the vehicle-aware planner's card: a shipped network with the vehicle guard, "
                               "evaluated in the rover world of each fitted set (docs/vehicle.md)",
                               "qnav.export.vehicle_card", "add_arguments", "cmd_vehicle_card"),
    "sim": Subcommand("run the SITL vehicle simulator: the paper's world as an ArduPilot-Rover-like MAVLink 2 "
                      "vehicle (or, with --perception, as virtual sensors beside another vehicle)",
                      "qnav.sim.cli", "add_arguments", "run_sim", extra="base"),
    "rover": Subcommand("the rover motion model: `fit` its parameters to recorded drives of a real autopilot "
                        "(docs/vehicle.md)", "qnav.sim.rover_cli", "add_arguments", "run", extra="dev"),
    "run": Subcommand("the companion-computer runtime: drive a MAVLink vehicle with an exported .onnx model "
                      "(torch-free)", "qnav.runtime.run_cli", "add_arguments", "run", extra="base"),
    "demo": Subcommand("the whole system in one command: `qnav sim` + `qnav run` with the shipped model; writes "
                       "runs/demo/", "qnav.cli.demo", "add_arguments", "run", extra="base"),
    "plot": Subcommand("pictures: `policy` (greedy action quiver and max-Q), `episodes` (evaluated paths) and "
                       "`training` (a run's curve)", "qnav.train.plot", "add_arguments", "run"),
    "bench": Subcommand("benchmarks: `latency` (runtime step) and `tables` (the paper's comparison tables)",
                        "qnav.bench.cli", "add_arguments", "run", extra="all"),
    "maps": Subcommand("list the built-in maps (or check one map file) with their content hashes", "qnav.cli.main",
                       "_maps_arguments", "_cmd_maps", extra="base"),
    "version": Subcommand("print the qnav version (deprecated: use `qnav --version`)", "qnav.cli.main",
                          "_no_arguments", "_cmd_version", extra="base"),
}
#: Handlers that take a planner from the planners room (the exact optimum): handed in here, the top.
_WITH_EXACT = {"eval", "card", "sweep"}
#: Handlers that take the model card writer from the export room.
_WITH_CARD = {"sweep"}


def _no_arguments(p: argparse.ArgumentParser) -> None:
    """No options."""


def _maps_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("map", nargs="?", help="map name or path to validate")


def _cmd_version(args: argparse.Namespace) -> int:
    print(f"qnav {qnav_version()}")
    print("qnav: note: `qnav version` is deprecated, use `qnav --version`", file=sys.stderr)
    return 0


def _cmd_maps(args: argparse.Namespace) -> int:
    from qnav.core.maps import builtin_map_names, load_map

    names = [args.map] if args.map else builtin_map_names()
    for name in names:
        m = load_map(name)
        print(f"{m.name:10s} {m.width:g}x{m.height:g}  {m.n_polygons} polygons  hash {m.short_hash}  {m.description}")
    return 0


def _import(name: str, sub: Subcommand):
    try:
        return importlib.import_module(sub.module)
    except ImportError as exc:
        missing = getattr(exc, "name", None) or str(exc)
        raise QnavError(f"`qnav {name}` needs {missing!r}: pip install 'qnav[{sub.extra}]'") from None


def _exact_bound(args: argparse.Namespace):
    """The exact-optimum comparison of ``qnav eval --exact`` and ``qnav card``: a planner (scipy)."""
    if not getattr(args, "exact", True):
        return None
    from qnav.planners.bounds import against_exact

    return against_exact


def _handler(name: str, sub: Subcommand) -> Callable[[argparse.Namespace], int]:
    def run(args: argparse.Namespace) -> int:
        fn = getattr(_import(name, sub), sub.handler)
        if name in _WITH_CARD:
            from qnav.export.card import write_card

            return fn(args, exact=_exact_bound(args), card=write_card)
        if name in _WITH_EXACT:
            return fn(args, exact=_exact_bound(args))
        return fn(args)

    return run


def _verbose(argv: Sequence[str]) -> bool:
    """Whether ``-v`` / ``--verbose`` comes before the subcommand."""
    for word in argv:
        if not word.startswith("-"):
            return False
        if word in ("-v", "--verbose"):
            return True
    return False


def _chosen(argv: Sequence[str]) -> str | None:
    """The subcommand named on the command line (the first word that is not an option), if any."""
    for word in argv:
        if not word.startswith("-"):
            return word if word in SUBCOMMANDS else None
    return None


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The parser; only the chosen subcommand (every one when ``argv`` is None) gets its arguments."""
    chosen = None if argv is None else _chosen(argv)
    parser = _Parser(prog="qnav", description="Real-time DQN path planning: train, export, simulate, run.")
    parser.add_argument("--version", action="version", version=f"qnav {qnav_version()}")
    parser.add_argument("-v", "--verbose", action="store_true",
                        help=f"say on stderr where a compiled module is missing or stale and its Python twins run "
                        f"(sets {native.VERBOSE}=1; {native.SWITCH}=0 runs the Python twins everywhere)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    for name, spec in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=spec.help, description=spec.help)
        if argv is None or name == chosen:
            getattr(_import(name, spec), spec.add_arguments)(p)
        p.set_defaults(handler=_handler(name, spec))
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if _verbose(argv):  # before any subcommand module loads the compiled code (and for the processes it starts)
        os.environ[native.VERBOSE] = "1"
    try:
        parser = build_parser(argv)
    except QnavError as exc:
        print(f"qnav: error: {exc}", file=sys.stderr)
        return exc.exit_code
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
