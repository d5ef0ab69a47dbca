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


def same_file(a, b) -> bool:
    """Whether two paths name one file: the same device and inode, so also through a symlink or a hard link
    (False when either does not exist)."""
    try:
        sa, sb = os.stat(a), os.stat(b)
    except (OSError, ValueError):
        return False
    return (sa.st_dev, sa.st_ino) == (sb.st_dev, sb.st_ino)


def file_ids(paths) -> dict:
    """``{(st_dev, st_ino): path}`` of the paths that exist (symlinks followed), to tell whether an output path is
    one of them (:func:`same_file` against many)."""
    ids = {}
    for p in paths:
        try:
            st = os.stat(p)
        except (OSError, ValueError):
            continue
        ids.setdefault((st.st_dev, st.st_ino), p)
    return ids


def file_id(path):
    """``(st_dev, st_ino)`` of ``path`` (symlinks followed), None when it does not exist."""
    try:
        st = os.stat(path)
    except (OSError, ValueError):
        return None
    return st.st_dev, st.st_ino


def cannot_write_in(folder) -> str | None:
    """Why a new file cannot be created in ``folder`` (the system's words: "Permission denied", "Read-only file
    system", ...), or None when it can: a temporary file (:func:`temp_prefix`) is created there and removed. This
    is what really fails, also for root, whom file modes do not stop."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=temp_prefix(), suffix=".probe", dir=folder)
    except OSError as e:
        return e.strerror or str(e)
    os.close(fd)
    os.unlink(tmp)
    return None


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
