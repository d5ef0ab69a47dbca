"""PX4 ULog (``.ulg``) reader: a thin shell over pyulog, which is already columnar (LOGS.md §C: ~50 MB/s).

For ingest only the topics the canonical dataset uses are loaded (pyulog's name filter is faster than a full load);
``logtools info`` loads every topic, which costs about half as much again (0.08 s against 0.05 s on the 4 MB
``pyulog_sample.ulg``), so that its message counts are pyulog's.

A file may hold several logs one after the other (``cat a.ulg b.ulg``): pyulog reads the first and stops at the
second header. :func:`ulog_sessions` finds every header (the ULog magic, which a log holds once, at its start) and
:func:`open_ulog` reads the one asked for.
"""

from __future__ import annotations

import io
import mmap
import os

from infra.errors import LogError
from logtools.readers.source import open_regular

ULOG_MAGIC = b"ULog\x01\x12\x35"
TOPICS = ("vehicle_local_position", "vehicle_attitude", "battery_status")


def ulog_sessions(path: str | os.PathLike) -> list[tuple[int, int]]:
    """The byte ranges ``(start, end)`` of the logs in a ULog file, in file order (one range for a plain log).
    LogError when the file does not begin with the ULog magic."""
    path = os.fspath(path)
    with open_regular(path) as f:
        if f.read(len(ULOG_MAGIC)) != ULOG_MAGIC:
            raise LogError(path, "not a PX4 ULog (bad magic)")
        size = os.fstat(f.fileno()).st_size
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as mm:
            starts = [0]
            while True:
                k = mm.find(ULOG_MAGIC, starts[-1] + 1)
                if k < 0:
                    break
                starts.append(k)
    return list(zip(starts, starts[1:] + [size]))


def open_ulog(path: str | os.PathLike, topics=TOPICS, full: bool = False, span: tuple[int, int] | None = None):
    """Parse a ULog; ``full`` loads every topic (for ``logtools info``); ``span``: the byte range of one log of a
    file holding several (:func:`ulog_sessions`), None for the file as pyulog reads it. Raises LogError on a bad
    file."""
    from pyulog import ULog

    path = os.fspath(path)
    with open_regular(path) as f:
        if span is not None:
            f.seek(span[0])
            data = f.read(span[1] - span[0])
            head = data[:len(ULOG_MAGIC)]
        else:
            data = None
            head = f.read(len(ULOG_MAGIC))
    if head != ULOG_MAGIC:
        raise LogError(path, "not a PX4 ULog (bad magic)")
    try:
        return ULog(path if data is None else io.BytesIO(data), None if full else list(topics),
                    disable_str_exceptions=True)
    except Exception as e:  # pyulog raises assorted types on corrupt input
        raise LogError(path, f"corrupt ULog ({type(e).__name__}: {str(e)[:80]})") from None
