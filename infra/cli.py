"""What every command line of the project shares: the usage error, a parser that reports one line instead of a
usage dump, and the ``--params`` loader. The exit codes (DESIGN): 0 done, 2 bad input or usage (one line on stderr,
no traceback), 3 link lost / failsafe, 1 a bug.
"""

from __future__ import annotations

import argparse
import sys

EXIT_DONE, EXIT_BUG, EXIT_USAGE, EXIT_FAILSAFE = 0, 1, 2, 3


class UsageError(Exception):
    """Bad usage or input of a command: the message is the one line printed (the command prefixes its name).

    ``prog`` is the program (or ``program subcommand``) whose :class:`UsageParser` refused the arguments, None when
    the command itself raised the error."""

    def __init__(self, message: str, prog: str | None = None):
        super().__init__(message)
        self.prog = prog


class UsageParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors raise :class:`UsageError` (one line, exit 2) instead of printing usage."""

    def error(self, message):
        raise UsageError(message, self.prog)


def parse_args_or_exit(parser: UsageParser, argv: list[str] | None = None) -> argparse.Namespace:
    """``parser.parse_args(argv)``; on a usage error, one line ``PROG: message`` on stderr and ``SystemExit(2)``
    (``PROG`` the refusing parser's, e.g. ``logtools ingest``), as argparse exits but without the usage dump."""
    try:
        return parser.parse_args(argv)
    except UsageError as exc:
        sys.stderr.write(f"{exc.prog or parser.prog}: {exc}\n")
        raise SystemExit(EXIT_USAGE) from None


def load_params(spec: str, flag: str = "--params"):
    """Plant parameters from a preset name or a TOML file (:func:`sitl.model.params.params_from_spec`);
    :class:`UsageError` naming ``flag`` and ``spec`` on anything unusable."""
    from sitl.model.params import params_from_spec
    try:
        return params_from_spec(spec)
    except ValueError as exc:
        raise UsageError(f"{flag} {spec}: {exc}") from None
