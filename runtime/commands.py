"""Where subcommands from the other subpackages are hooked into the ``qnav`` CLI.

Each entry adds its arguments here but imports its implementation only when run, so ``qnav run`` and
``qnav sim`` work without torch.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

Handler = Callable[[argparse.Namespace], int]


def _run_sim(args: argparse.Namespace) -> int:
    from qnav.sim.cli import run_sim

    return run_sim(args)


def register(commands: dict) -> None:
    """Add the optional subcommands to the CLI registry."""
    from qnav.sim import cli as sim_cli  # import-light: it only declares arguments

    commands["sim"] = ("run the SITL vehicle simulator: the paper's world as an ArduPilot-Rover-like MAVLink 2 "
                       "vehicle (or, with --perception, as virtual sensors beside another vehicle)",
                       sim_cli.add_arguments, _run_sim)
