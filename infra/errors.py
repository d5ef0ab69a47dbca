"""The one error type that means "this input is bad", and how the command line reports it.

Every reader and every command raises :class:`LogError` for input it cannot use. The CLI turns it into one line on
stderr naming the file and the problem, and exit code 2 (see DESIGN.md, "Exit codes").
"""

from __future__ import annotations

import os


class LogError(Exception):
    """Bad or unusable input: a missing, empty, truncated or foreign file, or a dataset lacking what is asked of it.

    Parameters
    ----------
    path : str or os.PathLike or None
        The file the problem is in (None when there is no file, e.g. a bad option).
    problem : str
        One short sentence, lower case, no trailing period.
    """

    def __init__(self, path: str | os.PathLike | None, problem: str):
        self.path = None if path is None else os.fspath(path)
        self.problem = problem
        super().__init__(self.line())

    def line(self) -> str:
        """The single line the CLI prints."""
        if self.path is None:
            return self.problem
        return f"{self.path}: {self.problem}"
