"""Log readers: bytes to arrays, one module per format. What the messages mean lives in :mod:`logtools.channels`."""

from __future__ import annotations

import os

from infra.errors import LogError

_DATAFLASH_HEAD = b"\xa3\x95\x80"
_ULOG_MAGIC = b"ULog\x01\x12\x35"


def detect_format(path: str | os.PathLike) -> str:
    """'dataflash', 'tlog' or 'ulog', from the file's content (not its name). Raises LogError otherwise."""
    path = os.fspath(path)
    if os.path.isdir(path):
        raise LogError(path, "is a directory, not a log")
    try:
        with open(path, "rb") as f:
            head = f.read(1 << 16)
    except FileNotFoundError:
        raise LogError(path, "no such file") from None
    except PermissionError:
        raise LogError(path, "permission denied") from None
    if not head:
        raise LogError(path, "empty file")
    if head.startswith(_ULOG_MAGIC):
        return "ulog"
    if head.startswith(b"\xa3\x95") or _DATAFLASH_HEAD in head[:4096]:
        return "dataflash"
    if len(head) >= 9 and head[8] in (0xFE, 0xFD):
        return "tlog"
    if head[:4096].lstrip().startswith(b"FMT,"):
        raise LogError(path, "a text DataFlash log; convert it to .bin (only binary logs are read)")
    raise LogError(path, "not a flight log this tool reads (expected ArduPilot .bin, MAVLink .tlog or PX4 .ulg)")
