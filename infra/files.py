"""Writing outputs safely: everything is written under a temporary name and renamed into place."""

from __future__ import annotations

import contextlib
import os
import socket
import tempfile


def shareable(path) -> None:
    """Give a temporary file or folder the mode the user's umask gives new ones, before it is renamed into place:
    ``tempfile.mkstemp`` / ``mkdtemp`` make them private (0600 / 0700), and the outputs are the user's files."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, (0o777 if os.path.isdir(path) else 0o666) & ~umask)


@contextlib.contextmanager
def replacing(path, suffix: str = ""):
    """``with replacing(out) as tmp: write(tmp)``: a temporary name beside ``path`` (:func:`temp_prefix`, with the
    user's file mode) to write to, renamed onto ``path`` when the block ends; removed, with ``path`` untouched, when
    the block raises (or is interrupted)."""
    fd, tmp = tempfile.mkstemp(prefix=temp_prefix(), suffix=suffix, dir=os.path.dirname(os.path.abspath(path)))
    os.close(fd)
    shareable(tmp)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def remove_stale_temporaries(out_dir: str) -> list[str]:
    """Temporary outputs (``.tmp-HOST-PID-*``) left under ``out_dir`` by processes of this host that have ended."""
    removed = []
    for root, _, files in os.walk(out_dir):
        for f in files:
            if not f.startswith(".tmp-"):
                continue
            parts = f.split("-")
            if len(parts) < 4 or parts[1] != _host() or not parts[2].isdigit():
                continue
            pid = int(parts[2])
            try:
                os.kill(pid, 0)
                continue                    # still running
            except ProcessLookupError:
                pass
            except PermissionError:
                continue
            p = os.path.join(root, f)
            try:
                os.unlink(p)
                removed.append(p)
            except OSError:
                pass
    return removed


def temp_prefix() -> str:
    """Prefix of every temporary output: host and pid, so a later run can tell an abandoned one from a live one."""
    return f".tmp-{_host()}-{os.getpid()}-"


def _host() -> str:
    return socket.gethostname().replace("-", "_")
