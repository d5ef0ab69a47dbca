"""A read-only memory map of a log file, with the bad-input errors every reader gives in the same words."""

from __future__ import annotations

import mmap
import os

import numpy as np

from infra.errors import LogError
from logtools.readers.source import open_regular


class MappedFile:
    """Base of the binary readers: maps ``path`` on :meth:`_map`, unmaps on :meth:`close` (constructors do no I/O)."""

    def __init__(self, path: str | os.PathLike):
        self.path = os.fspath(path)
        self._file = None
        self._mm = None
        self._buf: np.ndarray | None = None

    def _map(self) -> np.ndarray:
        """Open and map the file as uint8; LogError for a missing, unreadable, directory or empty file, or anything
        but a regular file (a FIFO, a device, a socket: refused without waiting or reading)."""
        self._file = open_regular(self.path)
        if os.fstat(self._file.fileno()).st_size == 0:
            self.close()
            raise LogError(self.path, "empty file")
        self._mm = mmap.mmap(self._file.fileno(), 0, access=mmap.ACCESS_READ)
        self._buf = np.frombuffer(self._mm, dtype=np.uint8)
        return self._buf

    def _release_pages(self, start: int = 0, length: int = 0) -> None:
        """Drop mapped pages of the file from this process (they stay in the page cache).

        A reader walks every byte once and each decode reads the records it gathers; without this, every page read
        stays counted in the process's memory and a 1 GB log costs 1 GB of resident memory.
        """
        if self._mm is None or not hasattr(self._mm, "madvise") or not hasattr(mmap, "MADV_DONTNEED"):
            return
        lo = (start // mmap.PAGESIZE) * mmap.PAGESIZE
        if length:
            self._mm.madvise(mmap.MADV_DONTNEED, lo, min(length + start - lo, len(self._mm) - lo))
        else:
            self._mm.madvise(mmap.MADV_DONTNEED, lo)

    def close(self) -> None:
        self._buf = None
        if self._mm is not None:
            try:
                self._mm.close()
            except BufferError:  # a caller still holds a view; the map goes with it
                pass
            self._mm = None
        if self._file is not None:
            self._file.close()
            self._file = None

    def __exit__(self, *exc) -> None:
        self.close()
