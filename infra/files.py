"""Writing outputs safely: everything is written under a temporary name and renamed into place, durably.

Durable: the data is on disk before the new name points at it (the file is fsync'ed before the rename) and the
rename itself is on disk when the writer returns (its folder is fsync'ed after), so a power cut right after a
"written" output leaves the old output or the new one, never an empty file. Temporary files and folders are
created with the modes a new file gets from the process's umask (the kernel applies it to ``os.open``/``os.mkdir``),
so nothing here reads or changes the umask, which is process-wide and would race with threads writing in parallel.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
import socket

_ATTEMPTS = 100


def _temp_name(folder, prefix: str | None, suffix: str) -> str:
    return os.path.join(folder, f"{temp_prefix() if prefix is None else prefix}{secrets.token_hex(4)}{suffix}")


def new_temp_file(folder, suffix: str = "", prefix: str | None = None) -> str:
    """Create an empty file with a fresh temporary name (:func:`temp_prefix`) in ``folder`` and return its path; its
    mode is what the umask makes of 0666, as for any new file of the user's."""
    for _ in range(_ATTEMPTS):
        path = _temp_name(folder, prefix, suffix)
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o666)
        except FileExistsError:
            continue
        os.close(fd)
        return path
    raise FileExistsError(f"no free temporary name in {folder}")


def new_temp_dir(folder, prefix: str | None = None) -> str:
    """Create an empty folder with a fresh temporary name in ``folder``; its mode is what the umask makes of 0777."""
    for _ in range(_ATTEMPTS):
        path = _temp_name(folder, prefix, "")
        try:
            os.mkdir(path, 0o777)
        except FileExistsError:
            continue
        return path
    raise FileExistsError(f"no free temporary name in {folder}")


def sync_path(path) -> None:
    """fsync a file, or a folder and everything below it (the files' data and the folders' entries)."""
    if os.path.isdir(path):
        for root, dirs, files in os.walk(path, topdown=False):
            for f in files:
                _fsync(os.path.join(root, f))
            _fsync(root)
    else:
        _fsync(path)


def _fsync(path) -> None:
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0) if os.path.isdir(path) else os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def sync_folder_of(path) -> None:
    """fsync the folder that holds ``path``, so that a rename or a new entry there is on disk."""
    _fsync(os.path.dirname(os.path.abspath(path)) or ".")


def install(tmp, path) -> None:
    """Rename a finished temporary file or folder onto ``path``, durably: ``tmp`` fsync'ed first, the folder after.
    A folder replaces only a missing ``path`` (or an empty folder); the caller moves an old one away first."""
    sync_path(tmp)
    os.replace(tmp, path)
    sync_folder_of(path)


@contextlib.contextmanager
def replacing(path, suffix: str = ""):
    """``with replacing(out) as tmp: write(tmp)``: a temporary name beside ``path`` (:func:`temp_prefix`, with the
    user's file mode) to write to, installed onto ``path`` (:func:`install`: fsync, rename, fsync of the folder)
    when the block ends; removed, with ``path`` untouched, when the block raises (or is interrupted)."""
    tmp = new_temp_file(os.path.dirname(os.path.abspath(path)), suffix)
    try:
        yield tmp
        install(tmp, path)
    except BaseException:
        if os.path.isdir(tmp) and not os.path.islink(tmp):
            shutil.rmtree(tmp, ignore_errors=True)
        elif os.path.lexists(tmp):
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
        tmp = new_temp_file(folder, ".probe")
    except OSError as e:
        return e.strerror or str(e)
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
