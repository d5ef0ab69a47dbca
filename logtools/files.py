"""Writing outputs safely: everything is written under a temporary name and renamed into place."""

from __future__ import annotations

import os


def shareable(path) -> None:
    """Give a temporary file or folder the mode the user's umask gives new ones, before it is renamed into place:
    ``tempfile.mkstemp`` / ``mkdtemp`` make them private (0600 / 0700), and the outputs are the user's files."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, (0o777 if os.path.isdir(path) else 0o666) & ~umask)
