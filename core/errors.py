"""The one exception type for user errors: the CLI prints its message on one line and exits non-zero."""


class QnavError(Exception):
    """A user error (bad flag, missing or corrupt file, invalid option): message only, no traceback."""

    exit_code = 2
