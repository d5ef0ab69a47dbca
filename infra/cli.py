"""What every command line of the project shares: the usage error, a parser that reports one line instead of a
usage dump, the ``--params`` loader and the stop signals. The exit codes (DESIGN): 0 done, 2 bad input or usage (one
line on stderr, no traceback), 3 link lost / failsafe, 1 a bug, 128 + N stopped by signal N (130 SIGINT, 143
SIGTERM, 129 SIGHUP).
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys

EXIT_DONE, EXIT_BUG, EXIT_USAGE, EXIT_FAILSAFE = 0, 1, 2, 3


class UsageError(Exception):
    """Bad usage or input of a command: the message is the one line printed (the command prefixes its name).

    ``prog`` is the program (or ``program subcommand``) whose :class:`UsageParser` refused the arguments, None when
    the command itself raised the error."""

    def __init__(self, message: str, prog: str | None = None):
        super().__init__(message)
        self.prog = prog


def read_json_option(path, flag: str):
    """The JSON content of a file an option names (``--model``, ``--plan``, ``--params``), or :class:`UsageError`:
    one line naming the flag, the file and the problem (missing, unreadable, not UTF-8, not JSON)."""
    import json
    import pathlib
    try:
        return json.loads(pathlib.Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise UsageError(f"{flag} {path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise UsageError(f"{flag} {path}: not a JSON text file") from None
    except json.JSONDecodeError as exc:
        raise UsageError(f"{flag} {path}: not JSON ({exc})") from None


class UsageParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors raise :class:`UsageError` (one line, exit 2) instead of printing usage."""

    def error(self, message):
        raise UsageError(message, self.prog)


class Stopped(BaseException):
    """A stop signal, raised in the main thread where the program was (a BaseException, like KeyboardInterrupt, so
    that only ``finally`` blocks and the command's own stop handling see it). The exit code is :attr:`exit_code`."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class StopGuard:
    """What :func:`stop_signals` yields: :attr:`signum`, the first stop signal received (None so far), and
    :meth:`hold`, after which signals are only noted, never raised (call it before the cleanup)."""

    def __init__(self):
        self.signum: int | None = None
        self.holding = False

    def hold(self) -> None:
        self.holding = True

    @property
    def exit_code(self) -> int | None:
        return None if self.signum is None else 128 + self.signum


@contextlib.contextmanager
def stop_signals(signals=STOP_SIGNALS):
    """Inside the block, SIGINT, SIGTERM and SIGHUP (what Ctrl-C, ``timeout``, systemd and a closed terminal send)
    raise :class:`Stopped` once; later ones (and any after :meth:`StopGuard.hold`) are only noted, so the cleanup
    runs to its end: put the cleanup inside the block, after ``guard.hold()``. The previous handlers are back after
    the block. Main thread only (Python runs handlers there)."""
    guard = StopGuard()
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield guard                     # signals reach the main thread only: nothing to install here
        return

    def handler(signum, frame):
        first = guard.signum is None
        if first:
            guard.signum = signum
        if first and not guard.holding:
            guard.holding = True
            raise Stopped(signum)

    old = {sig: signal.signal(sig, handler) for sig in signals}
    try:
        yield guard
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)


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
