"""PX4 ULog (``.ulg``) reader: a thin shell over pyulog, which is already columnar (LOGS.md §C: ~50 MB/s).

Only the topics the canonical dataset uses are loaded (pyulog's name filter is faster than a full load).
"""

from __future__ import annotations

import os

from infra.errors import LogError
from logtools.readers.source import open_regular

ULOG_MAGIC = b"ULog\x01\x12\x35"
TOPICS = ("vehicle_local_position", "vehicle_attitude", "battery_status")


def open_ulog(path: str | os.PathLike, topics=TOPICS, full: bool = False):
    """Parse a ULog; ``full`` loads every topic (for ``logtools info``). Raises LogError on a bad file."""
    from pyulog import ULog

    path = os.fspath(path)
    with open_regular(path) as f:
        head = f.read(len(ULOG_MAGIC))
    if head != ULOG_MAGIC:
        raise LogError(path, "not a PX4 ULog (bad magic)")
    try:
        return ULog(path, None if full else list(topics), disable_str_exceptions=True)
    except Exception as e:  # pyulog raises assorted types on corrupt input
        raise LogError(path, f"corrupt ULog ({type(e).__name__}: {str(e)[:80]})") from None
