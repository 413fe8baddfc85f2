"""Where subcommands from the other subpackages are hooked into the ``qnav`` CLI.

Each entry adds its arguments here but imports its implementation only when run, so ``qnav run`` and
``qnav sim`` work without torch.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

Handler = Callable[[argparse.Namespace], int]


def _lazy(module: str, attr: str) -> Callable:
    """A handler or argument-adder imported from ``module`` only when called."""

    def call(*args, **kwargs):
        import importlib

        try:
            mod = importlib.import_module(module)
        except ImportError as exc:
            from qnav.core.errors import QnavError

            missing = getattr(exc, "name", None) or str(exc)
            raise QnavError(f"this command needs {missing!r}: pip install 'qnav[train]'") from None
        return getattr(mod, attr)(*args, **kwargs)

    return call


def _run_sim(args: argparse.Namespace) -> int:
    from qnav.sim.cli import run_sim

    return run_sim(args)


def register(commands: dict) -> None:
    """Add the optional subcommands to the CLI registry."""
    from qnav.sim import cli as sim_cli  # import-light: it only declares arguments

    commands["sim"] = ("run the SITL vehicle simulator: the paper's world as an ArduPilot-Rover-like MAVLink 2 "
                       "vehicle (or, with --perception, as virtual sensors beside another vehicle)",
                       sim_cli.add_arguments, _run_sim)
    from qnav.cli import demo  # import-light: they only declare arguments
    from qnav.runtime import run_cli

    commands["run"] = ("the companion-computer runtime: drive a MAVLink vehicle with an exported .onnx model "
                       "(torch-free)", run_cli.add_arguments, run_cli.run)
    commands["demo"] = ("the whole system in one command: `qnav sim` + `qnav run` with the shipped model; "
                        "writes runs/demo/", demo.add_arguments, demo.run)
    from qnav.train import cli as train_cli  # torch-free: it only declares arguments

    commands["train"] = ("train a Dueling Double DQN planner", train_cli.add_train_arguments,
                         _lazy("qnav.train.cli", "cmd_train"))
    commands["eval"] = ("evaluate a model (.pt or .onnx) on seeded episodes", train_cli.add_eval_arguments,
                        _lazy("qnav.train.cli", "cmd_eval"))
    commands["export"] = ("export a checkpoint to a verified, self-describing ONNX model",
                          train_cli.add_export_arguments, _lazy("qnav.train.cli", "cmd_export"))
    from qnav.train import plot

    commands["plot"] = ("pictures: `policy` (greedy action quiver and max-Q) and `episodes` (evaluated paths)",
                        plot.add_arguments, _lazy("qnav.train.plot", "run"))
    from qnav.bench import cli as bench_cli

    commands["bench"] = ("benchmarks: `latency` (runtime step) and `tables` (the paper's comparison tables)",
                         bench_cli.add_arguments, bench_cli.run)
    from qnav.train import card

    commands["card"] = ("build the shipped model (.pt, .onnx) and its model card from a training run",
                        card.add_card_arguments, _lazy("qnav.train.card", "cmd_card"))
