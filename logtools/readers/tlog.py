"""MAVLink telemetry log (``.tlog``) reader: bytes only, no meaning, vectorised with numpy. The walk over the
records and the CRC check are :mod:`logtools.readers.tlog_walk`; the message layouts come from pymavlink's dialect
(:mod:`logtools.readers.mavlink_dialect`); this module decodes the good frames into columns.

Decoding copies the payloads of one message id into records of the message's packed structured dtype,
zero-padded where MAVLink 2 dropped trailing zero bytes. MAVLink has no scaled wire types (unlike DataFlash's
``c``/``L``...), so the columns are the raw wire values, exactly as pymavlink gives them: ``lat`` in degE7,
``voltage_battery`` in mV, and so on.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from infra.errors import LogError
from logtools.readers.mapped import MappedFile
from logtools.readers.mavlink_dialect import Dialect, MessageLayout, dialect
from logtools.readers.tlog_walk import (HEADER_V1, HEADER_V2, MIN_COVERED_FRACTION, TIME_BYTES, blocks, frame_shapes,
                                        walk_vectorised)


def decode_chars(col: np.ndarray) -> np.ndarray:
    """``char[N]`` values to str as pymavlink gives them: cut at the first NUL, ASCII with U+FFFD for other bytes.

    Decoded once per distinct value (names and texts repeat a lot).
    """
    uniq, inv = np.unique(col, return_inverse=True)
    texts = np.array([bytes(u).split(b"\x00", 1)[0].decode("ascii", errors="replace") for u in uniq], dtype=object)
    return texts[inv.reshape(-1)]


@dataclass
class TlogTable:
    """All valid messages of one name, in file order, as columns.

    Attributes
    ----------
    name : str
        MAVLink message name, e.g. ``"ATTITUDE"``.
    msgid : int
    timestamp_us : numpy.ndarray
        int64, the tlog's UNIX time of each message in microseconds (when the logger received it).
    sysid, compid : numpy.ndarray
        uint8, the sending system and component.
    columns : dict of str to numpy.ndarray
        Every field in definition order, named as pymavlink names it, values as pymavlink's decoded attributes:
        numbers in their wire type (raw MAVLink units, e.g. ``time_boot_ms`` in ms, ``lat`` in degE7), ``char[N]`` as
        object arrays of str, other arrays as 2-D arrays (one row per message). Extension fields missing from a frame
        (MAVLink 1, or truncated by the sender) read as 0, as in pymavlink.
    """

    name: str
    msgid: int
    timestamp_us: np.ndarray
    sysid: np.ndarray
    compid: np.ndarray
    columns: dict[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.timestamp_us.size)


class TlogLog(MappedFile):
    """An opened ``.tlog``. Nothing is read until :meth:`open` is called (constructors do no I/O).

    Parameters
    ----------
    path : str or os.PathLike
    dialect : str
        pymavlink dialect whose message definitions decode the frames (default ``"ardupilotmega"``).

    Attributes
    ----------
    size_bytes : int
        File size in bytes.
    bad_frames : int
        Frames the walk stepped over but dropped: bad CRC, unknown message id, unsupported incompat flags, or cut by
        the end of the file.
    mavlink_versions : set of int
        MAVLink versions (1, 2) among the valid frames.
    """

    def __init__(self, path: str | os.PathLike, dialect: str = "ardupilotmega"):
        super().__init__(path)
        self.dialect = dialect
        self.size_bytes = 0
        self.bad_frames = 0
        self.mavlink_versions: set[int] = set()
        self._dia: Dialect | None = None
        self._counts: dict[int, int] | None = None  # valid messages per message id, once open

    # -- life cycle --------------------------------------------------------------------------------------------
    def open(self) -> "TlogLog":
        """Walk the file and check every frame. Raises :class:`LogError` for anything that is not a usable tlog."""
        self._dia = dialect(self.dialect)
        self.close()  # opening twice re-reads the file
        buf = self._map()
        try:
            self._index(buf)
        except BaseException:
            self.close()
            raise
        return self

    def _index(self, buf: np.ndarray) -> None:
        size = buf.shape[0]
        self.size_bytes = int(size)
        fr, valid, msgid, walk = walk_vectorised(buf, self._dia)
        # A cut last frame counts as tlog structure too: a short log cut inside a long frame is still a log.
        covered = min(size, int(fr.flen.sum(dtype=np.int64)) + TIME_BYTES * fr.pos.size + walk.cut_bytes)
        nvalid = int(valid.sum())
        if nvalid == 0:
            raise LogError(self.path, "not a MAVLink telemetry log (no frame with a good CRC found)")
        if covered < MIN_COVERED_FRACTION * size:
            raise LogError(self.path, f"not a MAVLink telemetry log (frames cover only {covered} of {size} bytes)")
        self.bad_frames = int(fr.pos.size - nvalid) + walk.truncated
        every = nvalid == fr.pos.size  # the usual case: no masking needed
        v2 = fr.v2 if every else fr.v2[valid]
        self.mavlink_versions = ({1} if not v2.all() else set()) | ({2} if v2.any() else set())
        self._pos = fr.pos if every else fr.pos[valid]
        # Message ids as small dense codes (index into the dialect's sorted ids): counting is one bincount, and each
        # read() finds its frames with one comparison over them.
        self._code = self._dia.code[msgid if every else msgid[valid]]
        hist = np.bincount(self._code, minlength=self._dia.ids.size)
        self._counts = {int(self._dia.ids[c]): int(hist[c]) for c in np.flatnonzero(hist)}

    def __enter__(self) -> "TlogLog":
        return self.open() if self._counts is None else self

    # -- contents ----------------------------------------------------------------------------------------------
    def _require_open(self) -> None:
        if self._counts is None:
            raise RuntimeError("TlogLog.open() has not been called")

    def counts(self) -> dict[str, int]:
        """Number of valid (CRC-checked) messages per message name, sorted by name."""
        self._require_open()
        names = {self._dia.classes[mid].msgname: c for mid, c in self._counts.items()}
        return dict(sorted(names.items()))

    def read(self, name: str) -> TlogTable | None:
        """All valid messages called ``name``, or None when the log has none (or the dialect has no such message)."""
        self._require_open()
        if self._buf is None:
            raise RuntimeError("TlogLog is closed")
        mid = self._dia.id_of.get(name)
        if mid is None or mid not in self._counts:
            return None
        code = int(self._dia.code[mid])
        return self._decode(self._dia.layout(mid), self._pos[self._code == code])

    def _decode(self, lay: MessageLayout, pos: np.ndarray) -> TlogTable:
        buf = self._buf
        fr = frame_shapes(buf, pos)
        f = pos + TIME_BYTES
        sysid = buf[f + np.where(fr.v2, 5, 3)]
        compid = buf[f + np.where(fr.v2, 6, 4)]
        ts = blocks(buf, TIME_BYTES, ">u8")[pos].astype(np.int64)

        # Payloads as records of the full layout. MAVLink 2 senders drop trailing zero bytes and MAVLink 1 frames
        # carry no extension fields, so a short payload is copied into a zeroed record; a longer one is cut to the
        # known fields (both as pymavlink does).
        full = lay.payload_length
        start = f + np.where(fr.v2, HEADER_V2, HEADER_V1)
        complete = fr.plen >= full
        if complete.all():
            rec = blocks(buf, full, lay.dtype)[start]
        else:
            rec = np.zeros(pos.size, lay.dtype)
            rec[complete] = blocks(buf, full, lay.dtype)[start[complete]]
            raw = rec.view(np.uint8).reshape(pos.size, full)
            short = np.flatnonzero(~complete)
            for length in np.unique(fr.plen[short]).tolist():
                if length:
                    sel = short[fr.plen[short] == length]
                    raw[sel, :length] = blocks(buf, length)[start[sel]].view(np.uint8).reshape(sel.size, length)
        cols: dict[str, np.ndarray] = {}
        for name in lay.fieldnames:
            v = rec[name]
            if name in lay.char_fields:
                cols[name] = decode_chars(v)
            else:
                cols[name] = np.ascontiguousarray(v.astype(v.dtype.newbyteorder("="), copy=False))
        return TlogTable(lay.name, lay.msgid, ts, sysid, compid, cols)


def open_tlog(path: str | os.PathLike, dialect: str = "ardupilotmega") -> TlogLog:
    """Open and walk a tlog; raises :class:`LogError` for anything that is not one."""
    return TlogLog(path, dialect).open()
