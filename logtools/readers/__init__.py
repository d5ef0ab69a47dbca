"""Log readers: bytes to arrays, one reader per format. What the messages mean lives in :mod:`logtools.channels`.

DataFlash ``.bin``: :mod:`~logtools.readers.dataflash_walk` finds the records, :mod:`~logtools.readers.dataflash`
decodes them. MAVLink ``.tlog``: :mod:`~logtools.readers.tlog_walk` finds and checks the frames with the layouts of
:mod:`~logtools.readers.mavlink_dialect`, :mod:`~logtools.readers.tlog` decodes them. PX4 ``.ulg``:
:mod:`~logtools.readers.ulog` (pyulog). :func:`detect_format` tells the formats apart by content.
:mod:`~logtools.readers.source` opens what the user gave: a regular file or standard input, compressed or not.
"""

from __future__ import annotations

import os

from infra.dataflash import FMT_ID, HEAD1, HEAD2
from infra.errors import LogError

_DATAFLASH_HEAD = bytes([HEAD1, HEAD2, FMT_ID])  # the first FMT record's header
_ULOG_MAGIC = b"ULog\x01\x12\x35"


def detect_format(path: str | os.PathLike) -> str:
    """'dataflash', 'tlog' or 'ulog', from the file's content (not its name); of the log inside a compressed file,
    for a compressed one. Raises LogError otherwise, and for anything but a regular file (never blocks on a FIFO)."""
    from logtools.readers.source import plain_head

    path = os.fspath(path)
    head, _ = plain_head(path)
    if not head:
        raise LogError(path, "empty file")
    if head.startswith(_ULOG_MAGIC):
        return "ulog"
    if head.startswith(_DATAFLASH_HEAD[:2]):
        return "dataflash"
    if head[257:262] == b"ustar":  # before the search for a FMT header: a tar of one .bin would be found by it
        raise LogError(path, "a tar archive; extract the log from it first")
    if _DATAFLASH_HEAD in head[:4096]:
        return "dataflash"
    if len(head) >= 9 and head[8] in (0xFE, 0xFD):
        return "tlog"
    if head[:4096].lstrip().startswith(b"FMT,"):
        raise LogError(path, "a text DataFlash log; convert it to .bin (only binary logs are read)")
    raise LogError(path, "not a flight log this tool reads (expected ArduPilot .bin, MAVLink .tlog or PX4 .ulg, "
                         "plain or compressed)")
