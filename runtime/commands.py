"""Where subcommands from the other subpackages are hooked into the ``qnav`` CLI.

Each entry adds its arguments here but imports its implementation only when run, so ``qnav run`` and
``qnav sim`` work without torch.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

Handler = Callable[[argparse.Namespace], int]


def register(commands: dict) -> None:
    """Add the optional subcommands to the CLI registry."""
