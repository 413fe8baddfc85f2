"""``python -m qnav.cli``: the ``qnav`` command."""

import sys

from qnav.cli.main import main

sys.exit(main())
