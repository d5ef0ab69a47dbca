"""The bytes of a log as the user gave them: a regular file or standard input (``-``), either of them possibly
compressed (gzip, xz, zstd, bzip2, or a zip of one file), recognised by content, not by name.

Anything else (a FIFO, a character or block device, a socket, a directory) is refused before a byte is read, so no
input can make a command wait on a pipe for ever or read ``/dev/zero`` for ever.

A compressed log is decompressed in chunks into a temporary file in ``$TMPDIR`` (DataFlash logs run to hundreds of
MB: never all in memory), which the readers then map like any log; the file is deleted when the source is closed.
At most :data:`MAX_DECOMPRESSED_BYTES` are written, so a zip bomb is refused instead of filling the disk. Standard
input is copied to a temporary file the same way (and hashed on the way), then read as a regular file.

Only one layer is read: a compressed log inside a compressed file is refused with a message saying so.
"""

from __future__ import annotations

import contextlib
import io
import os
import stat
import sys

from infra.errors import LogError

#: The most a compressed log (or standard input) may hold once decompressed; more is refused, not written.
MAX_DECOMPRESSED_BYTES = 8 << 30
#: The argument that means standard input, and the name a log read from it goes by in messages and metadata.
STDIN = "-"
STDIN_NAME = "<stdin>"
CHUNK = 1 << 20
#: How much compressed zstd data goes in per decompression call: zstd's ratio can exceed 30000:1 (RLE blocks), so
#: small pieces keep what one call returns bounded (a few tens of MB) without a streaming API that detects truncation.
_ZSTD_PIECE = 1 << 10


def compression_of(head: bytes) -> str | None:
    """'gzip', 'xz', 'zstd', 'bzip2' or 'zip' when ``head`` (a file's first bytes) starts with that format's magic,
    else None."""
    if head.startswith(b"\x1f\x8b\x08"):
        return "gzip"
    if head.startswith(b"\xfd7zXZ\x00"):
        return "xz"
    if head.startswith(b"\x28\xb5\x2f\xfd"):
        return "zstd"
    if len(head) >= 10 and head.startswith(b"BZh") and head[3:4].isdigit() \
            and head[4:10] in (b"\x31\x41\x59\x26\x53\x59", b"\x17\x72\x45\x38\x50\x90"):
        return "bzip2"
    if head.startswith((b"PK\x03\x04", b"PK\x05\x06")):
        return "zip"
    return None


def _kind(mode: int) -> str:
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISCHR(mode):
        return "a character device"
    if stat.S_ISBLK(mode):
        return "a block device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a file"


def _refuse_mode(path: str, mode: int) -> None:
    if stat.S_ISDIR(mode):
        raise LogError(path, "is a directory, not a log")
    if not stat.S_ISREG(mode):
        raise LogError(path, f"not a regular file ({_kind(mode)})")


def _os_error(path: str, e: OSError) -> LogError:
    if isinstance(e, FileNotFoundError):
        return LogError(path, "no such file")
    if isinstance(e, IsADirectoryError):
        return LogError(path, "is a directory, not a log")
    if isinstance(e, PermissionError):
        return LogError(path, "permission denied")
    return LogError(path, f"cannot read ({e.strerror or e})")


def open_regular(path: str | os.PathLike, name: str | None = None) -> io.BufferedReader:
    """``path`` opened for binary reading, if it is a regular file (through symlinks); else LogError saying what it
    is (``name`` in the message, default ``path``). Never blocks: the type is checked before the file is opened (so a
    device is never opened) and again on the open file, which is opened non-blocking (so a FIFO swapped in between
    cannot wait for a writer)."""
    path = os.fspath(path)
    name = path if name is None else name
    try:
        _refuse_mode(name, os.stat(path).st_mode)
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except OSError as e:
        raise _os_error(name, e) from None
    try:
        _refuse_mode(name, os.fstat(fd).st_mode)
        if hasattr(os, "set_blocking"):
            os.set_blocking(fd, True)
    except BaseException:
        os.close(fd)
        raise
    return os.fdopen(fd, "rb")


def sha256_regular(path: str | os.PathLike) -> str:
    """The sha256 of a regular file's bytes; LogError for anything else, without blocking or reading a device."""
    import hashlib

    h = hashlib.sha256()
    with open_regular(path) as f:
        for b in iter(lambda: f.read(1 << 22), b""):
            h.update(b)
    return h.hexdigest()


def _too_big(name: str, what: str) -> LogError:
    n = MAX_DECOMPRESSED_BYTES
    size = f"{n / (1 << 30):g} GiB" if n >= 1 << 30 else f"{n} bytes"
    return LogError(name, f"{what} more than {size}, the limit (logtools.readers.source.MAX_DECOMPRESSED_BYTES)")


@contextlib.contextmanager
def decompressing(raw, kind: str, name: str):
    """``(stream, member)``: the decompressed bytes of the open binary file ``raw`` (compressed as ``kind``) as a
    ``read(n)`` stream, and for a zip the name of the one file in it (a zip of several is a LogError naming ``name``).
    The decompressors' own errors come out as they are raised (EOFError for truncated data)."""
    if kind == "gzip":
        import gzip
        with gzip.GzipFile(fileobj=raw, mode="rb") as z:
            yield z, None
    elif kind == "xz":
        import lzma
        with lzma.LZMAFile(raw, "rb") as z:
            yield z, None
    elif kind == "bzip2":
        import bz2
        with bz2.BZ2File(raw, "rb") as z:
            yield z, None
    elif kind == "zstd":
        yield _ZstdReader(raw), None
    elif kind == "zip":
        import zipfile
        with zipfile.ZipFile(raw) as zf:
            files = [i for i in zf.infolist() if not i.is_dir()]
            if len(files) != 1:
                names = ", ".join(i.filename for i in files[:4]) + (", ..." if len(files) > 4 else "")
                raise LogError(name, f"a zip of {len(files)} files ({names}); only a zip of one log is read"
                               if files else "a zip with no file in it")
            if files[0].file_size > MAX_DECOMPRESSED_BYTES:
                raise _too_big(name, "decompresses to")
            with zf.open(files[0]) as z:
                yield z, files[0].filename
    else:
        raise ValueError(f"unknown compression {kind!r}")


def decompression_error(name: str, kind: str, e: BaseException) -> LogError:
    """The one line for a decompressor's error on the data of ``name``."""
    if isinstance(e, LogError):
        return e
    if isinstance(e, EOFError):
        return LogError(name, f"truncated {kind} data (the compressed stream ends early)")
    return LogError(name, f"corrupt {kind} data ({type(e).__name__}: {str(e)[:80]})")


def plain_head(path: str | os.PathLike, n: int = 1 << 16) -> tuple[bytes, str | None]:
    """The first ``n`` bytes of the log in ``path`` (decompressed when it is compressed) and its compression.
    LogError for a file that is not regular, or compressed data that cannot be read."""
    path = os.fspath(path)
    with open_regular(path) as f:
        head = f.read(n)
        kind = compression_of(head)
        if kind is None:
            return head, None
        f.seek(0)
        try:
            with decompressing(f, kind, path) as (z, _):
                return z.read(n), kind
        except Exception as e:  # each decompressor has its own error types (zlib.error, LZMAError, BadZipFile...)
            raise decompression_error(path, kind, e) from None


class LogSource:
    """A log opened for reading, as a context manager (constructors do no I/O).

    Attributes (after :meth:`open`)
    -------------------------------
    name : str
        What the log is called in messages and metadata: the path given, or ``<stdin>``.
    path : str
        A regular file holding the log's own bytes: the file given, or its decompressed copy.
    given : str
        The regular file holding the bytes as given (the file itself, or the copy of standard input): its size and
        sha256 are the source's.
    compression : str or None
        'gzip', 'xz', 'zstd', 'bzip2' or 'zip' (by content), None for a plain log.
    member : str or None
        For a zip, the name of the one file in it.
    size_bytes, decompressed_bytes : int
        Of the bytes as given, and of the log itself (equal when not compressed).
    sha256 : str or None
        Of the bytes as given, when it was computed on the way (standard input); None otherwise.
    """

    def __init__(self, path: str | os.PathLike):
        self.arg = os.fspath(path)
        self.name = STDIN_NAME if self.arg == STDIN else self.arg
        self.path = self.given = self.arg
        self.compression: str | None = None
        self.member: str | None = None
        self.size_bytes = self.decompressed_bytes = 0
        self.sha256: str | None = None
        self._temporaries: list[str] = []

    # ------------------------------------------------------------------------------------------------ opening
    def open(self) -> "LogSource":
        try:
            if self.arg == STDIN:
                self.given = self.path = self._spool_stdin()
            with open_regular(self.given, self.name) as f:
                self.size_bytes = os.fstat(f.fileno()).st_size
                head = f.read(16)
            self.decompressed_bytes = self.size_bytes
            self.compression = compression_of(head)
            if self.compression is not None:
                self.path = self._decompress()
        except BaseException:
            self.close()
            raise
        return self

    def _temporary(self) -> tuple[int, str]:
        import tempfile

        try:
            fd, path = tempfile.mkstemp(prefix="logtools-", suffix=".log")
        except OSError as e:
            raise LogError(self.name, f"cannot make a temporary file in {tempfile.gettempdir()} "
                                      f"({e.strerror or e})") from None
        self._temporaries.append(path)
        return fd, path

    def _copy(self, read, out, what: str, digest=None) -> int:
        """Copy ``read(CHUNK)`` pieces to the file ``out`` until empty; at most MAX_DECOMPRESSED_BYTES."""
        n = 0
        while True:
            b = read(CHUNK)
            if not b:
                return n
            n += len(b)
            if n > MAX_DECOMPRESSED_BYTES:
                raise _too_big(self.name, what)
            if digest is not None:
                digest.update(b)
            try:
                out.write(b)
            except OSError as e:
                import tempfile
                raise LogError(self.name, f"cannot write its copy in {tempfile.gettempdir()} "
                                          f"({e.strerror or e})") from None

    def _spool_stdin(self) -> str:
        stdin = sys.stdin.buffer if sys.stdin is not None and hasattr(sys.stdin, "buffer") else None
        if stdin is None:
            raise LogError(self.name, "there is no standard input")
        try:
            if os.isatty(stdin.fileno()):
                raise LogError(self.name, "is a terminal: pipe a log into it (LOG | logtools ... -)")
        except (OSError, ValueError, io.UnsupportedOperation):
            pass
        import hashlib

        fd, path = self._temporary()
        h = hashlib.sha256()
        with os.fdopen(fd, "wb") as out:
            self._copy(stdin.read, out, "holds", h)
        self.sha256 = h.hexdigest()
        return path

    def _decompress(self) -> str:
        kind = self.compression
        fd, path = self._temporary()
        try:
            with open_regular(self.given, self.name) as raw, os.fdopen(fd, "wb") as out:
                self.decompressed_bytes = self._decompress_into(raw, out)
        except Exception as e:  # each decompressor has its own error types (zlib.error, LZMAError, BadZipFile...)
            raise decompression_error(self.name, kind, e) from None
        if self.decompressed_bytes == 0:
            raise LogError(self.name, f"empty file (inside the {kind} data)")
        with open(path, "rb") as f:
            inner = compression_of(f.read(16))
        if inner is not None:
            raise LogError(self.name, f"{inner} data inside {kind} data: only one layer is read (decompress it once "
                                      "first)")
        return path

    def _decompress_into(self, raw, out) -> int:
        with decompressing(raw, self.compression, self.name) as (z, member):
            self.member = member
            return self._copy(z.read, out, "decompresses to")

    # ------------------------------------------------------------------------------------------------ closing
    def renamed(self, e: LogError) -> LogError:
        """``e`` naming the log as given where it names the temporary copy the readers read."""
        if e.path is not None and e.path in (self.path, self.given) and e.path != self.name:
            return LogError(self.name, e.problem)
        return e

    def close(self) -> None:
        while self._temporaries:
            try:
                os.unlink(self._temporaries.pop())
            except OSError:
                pass

    def __enter__(self) -> "LogSource":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()


class _ZstdReader:
    """zstd frames (one or several, concatenated) as a ``read(n)`` stream that raises EOFError when the data ends
    inside a frame (python-zstandard's own stream reader returns the partial output silently)."""

    def __init__(self, raw):
        import zstandard

        self._raw = raw
        self._dctx = zstandard.ZstdDecompressor()
        self._obj = None                 # the decompressor of the current frame
        self._in = memoryview(b"")       # compressed bytes read, from self._at on not yet fed in
        self._at = 0
        self._out = bytearray()
        self._done = False

    def read(self, n: int) -> bytes:
        while len(self._out) < n and not self._done:
            if self._at >= len(self._in):
                self._in, self._at = memoryview(self._raw.read(CHUNK)), 0
                if not len(self._in):
                    if self._obj is not None:
                        raise EOFError("zstd data ends inside a frame")
                    self._done = True
                    break
            if self._obj is None:
                self._obj = self._dctx.decompressobj()
            piece = self._in[self._at:self._at + _ZSTD_PIECE]
            self._at += len(piece)
            self._out += self._obj.decompress(piece)
            if self._obj.eof:            # a frame ended inside the piece: the rest starts the next one
                self._at -= len(self._obj.unused_data)
                self._obj = None
        b = bytes(self._out[:n])
        del self._out[:n]
        return b
