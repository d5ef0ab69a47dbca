"""ArduPilot DataFlash (``.bin``) log writer, producing logs laid out as ArduCopter 4.6 writes them.

The simulated vehicle logs hours of 10-50 Hz data, and the log-ingest tests need hybrid-drone logs that no public
log provides, so the writer is built around bulk, vectorised encoding (:mod:`sitl.flightlog.codec`): a block of
records of one type is one numpy structured array, turned into bytes in one go. What each value becomes on disk is
the codec's value convention; the bytes of each format character are :data:`infra.dataflash.FORMAT_CHARS`.

File layout (LOGS.md §B.5)
--------------------------
Each record is ``A3 95 <id>`` followed by the packed little-endian payload; the length is known only from the FMT
record for that id. The writer starts the file with the FMT describing FMT itself (id 128, 89 bytes, ``BBnNZ``),
then the FMTs of FMTU, UNIT and MULT, all UNIT and MULT records, and the FMTU records of those four types. Every other
type gets its FMT and FMTU written lazily, immediately before its first record, as 4.6 does. Ids come from the
layout table where it records the 4.6.2 id and that id is still free; otherwise (the dynamically numbered hybrid
types, or custom layouts) the highest free id is taken, counting down from 254 (the 4.6.2 log has its dynamically
numbered types at the top of the id range). 128 and the metadata ids (FMTU 118, UNIT 119, MULT 120) are never handed
out. FMTU records carry the TimeUS of the record that made them necessary, but never less than 256 µs (see
``DataFlashWriter._fmtu_bytes`` for the pymavlink quirk this avoids).

Errors
------
An unknown message name, or any value the codec refuses (:mod:`sitl.flightlog.codec`), raises :class:`ValueError`
naming the message and field. Validation happens before anything is written, so a failed call writes nothing.

Importing this module imports numpy and the standard library only.
"""

from __future__ import annotations

import math
import os
import secrets
from collections.abc import Iterable, Mapping

import numpy as np

from infra.dataflash import FMT_ID, MULTS, UNITS
from infra.files import sync_folder_of
from sitl.flightlog.codec import Codec, encode_columns, pack_record, record_times
from sitl.flightlog.layouts import LAYOUTS, Layout

__all__ = ["DataFlashWriter", "RecordBuffer"]

_META_NAMES = ("FMT", "FMTU", "UNIT", "MULT")
_MIN_FMTU_TIME_US = 256  # see DataFlashWriter._fmtu_bytes
_BLOCK_RECORDS = 1 << 16  # records merged per step, which bounds the padded block to a few MB


class DataFlashWriter:
    """Write an ArduPilot DataFlash log. Nothing touches the disk until :meth:`open`.

    The log is written to a hidden temporary file beside ``path`` and renamed to ``path`` by :meth:`close`, so
    ``path`` either does not exist or holds a complete log; :meth:`abort` removes the temporary file. As a context
    manager the writer opens on entry, closes on a normal exit and aborts when the block raises.

    ``live=True`` writes at ``path`` itself from the start, as a flight controller writes its log while it flies:
    what :meth:`flush` has handed to the system is in the file even if the process is killed, :meth:`close` makes it
    durable, and :meth:`abort` closes the file and keeps what was written (a flight's log is never thrown away).

    Parameters
    ----------
    path : str or os.PathLike
        Final location of the log.
    layouts : mapping of str to Layout
        Message types the writer knows, by name (default: :data:`sitl.flightlog.layouts.LAYOUTS`). FMT, FMTU, UNIT
        and MULT are always the built-in ones; a table that redefines them is refused.
    static_ids : bool
        Use each layout's recorded 4.6.2 ``type_id`` when it is free (default). False numbers every type
        dynamically, which gives logs whose ids differ from 4.6.2's, for testing that readers never rely on ids.
    buffer_bytes : int
        Size of the file buffer.
    live : bool
        Write at ``path`` as the records come (see above) instead of a temporary file renamed on close.

    Examples
    --------
    >>> with DataFlashWriter("flight.bin") as log:                       # doctest: +SKIP
    ...     log.param("BATT2_MONITOR", 17, default=0)
    ...     log.write_columns("ATT", {"TimeUS": t_us, "DesRoll": ..., ...})
    """

    def __init__(self, path: str | os.PathLike, layouts: Mapping[str, Layout] = LAYOUTS, *,
                 static_ids: bool = True, buffer_bytes: int = 1 << 20, live: bool = False):
        self.path = os.fspath(path)
        self.live = bool(live)
        table = dict(layouts)
        for meta in _META_NAMES:
            if meta in table and table[meta] != LAYOUTS[meta]:
                raise ValueError(f"layout {meta!r} is part of the file format and cannot be redefined")
            table[meta] = LAYOUTS[meta]
        for key, lay in table.items():
            if not isinstance(lay, Layout) or lay.name != key:
                raise ValueError(f"layouts[{key!r}] must be a Layout named {key!r}")
        self.layouts: dict[str, Layout] = table
        self.static_ids = static_ids
        self.buffer_bytes = int(buffer_bytes)
        self.temp_path: str | None = None
        self._file = None
        self._state = "new"
        self._codecs: dict[str, Codec] = {}
        self._used_ids: set[int] = set()
        self._announced: set[str] = set()
        self._buffers: list[RecordBuffer] = []
        self._reserved_static = {lay.type_id for lay in table.values() if lay.type_id is not None} \
            if static_ids else set()
        self.records_written = 0
        self.bytes_written = 0

    # -- life cycle ----------------------------------------------------------------------------------------------
    @property
    def is_open(self) -> bool:
        return self._state == "open"

    def open(self, time_us: int = 0) -> "DataFlashWriter":
        """Create the temporary file and write the log preamble.

        Parameters
        ----------
        time_us : int
            TimeUS (µs since boot) given to the UNIT, MULT and FMTU records of the preamble.

        Returns
        -------
        DataFlashWriter
            ``self``.
        """
        if self._state != "new":
            raise ValueError(f"{self.path}: a writer is opened once (it is {self._state})")
        folder, base = os.path.split(os.path.abspath(self.path))
        if self.live:
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_BINARY", 0), 0o666)
            self._open_file(fd, time_us)
            return self
        for _ in range(100):
            tmp = os.path.join(folder, f".{base}.{secrets.token_hex(6)}.part")
            try:
                fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
                break
            except FileExistsError:
                continue
        else:  # pragma: no cover - 100 collisions of 48 random bits
            raise OSError(f"could not create a temporary file beside {self.path}")
        self.temp_path = tmp
        self._open_file(fd, time_us)
        return self

    def _open_file(self, fd: int, time_us: int) -> None:
        self._file = os.fdopen(fd, "wb", buffering=self.buffer_bytes)
        self._state = "open"
        try:
            self._write_preamble(int(time_us))
        except BaseException:
            self.abort()
            raise

    def flush(self) -> None:
        """Hand everything written so far to the system (pending record buffers, then the file buffer): from here
        on it survives the process being killed (not a power cut: :meth:`close` fsyncs)."""
        if self._state != "open":
            return
        for buf in list(self._buffers):
            buf.flush()
        self._file.flush()

    def close(self) -> None:
        """Flush pending buffers, make the data durable and move the log to ``path`` (a live log is there already)."""
        if self._state != "open":
            if self._state in ("closed", "aborted"):
                return
            raise ValueError(f"{self.path}: the writer was never opened")
        try:
            for buf in list(self._buffers):
                buf.flush()
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
            self._file = None
            if not self.live:
                os.replace(self.temp_path, self.path)
            sync_folder_of(self.path)  # the new name on disk too
            self.temp_path = None
        except BaseException:
            self.abort()
            raise
        self._state = "closed"

    def abort(self) -> None:
        """Drop everything written: close and delete the temporary file; ``path`` is left untouched. A ``live``
        writer keeps its file: whole records up to the failure (the record buffers not yet encoded are dropped)."""
        if self._file is not None:
            try:
                self._file.close()
            except OSError:
                pass
            self._file = None
        if self.temp_path is not None:
            try:
                os.unlink(self.temp_path)
            except FileNotFoundError:
                pass
        for buf in self._buffers:
            buf._discard()
        if self._state != "closed":
            self._state = "aborted"

    def __enter__(self) -> "DataFlashWriter":
        if self._state == "new":
            self.open()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def __del__(self):
        # A writer dropped while open must not leave a stray .part file behind.
        try:
            if self._state == "open":
                self.abort()
        except Exception:
            pass

    # -- ids and formats -----------------------------------------------------------------------------------------
    def message_id(self, name: str) -> int:
        """The id ``name`` has (or will have) in this log."""
        return self._codec(name).type_id

    def _codec(self, name: str) -> Codec:
        codec = self._codecs.get(name)
        if codec is not None:
            return codec
        lay = self.layouts.get(name)
        if lay is None:
            raise ValueError(f"unknown message {name!r}; known: {', '.join(sorted(self.layouts))}")
        if name in _META_NAMES:
            type_id = lay.type_id
        elif self.static_ids and lay.type_id is not None and lay.type_id not in self._used_ids \
                and lay.type_id not in (FMT_ID, *(LAYOUTS[m].type_id for m in _META_NAMES)):
            type_id = lay.type_id
        else:
            type_id = self._free_id()
        self._used_ids.add(type_id)
        codec = self._codecs[name] = Codec(lay, type_id)
        return codec

    def _free_id(self) -> int:
        taken = self._used_ids | {FMT_ID} | {LAYOUTS[m].type_id for m in _META_NAMES}
        # First avoid ids that a static type of this table may still claim, then take anything free.
        for avoid in (self._reserved_static, set()):
            for i in range(254, -1, -1):
                if i not in taken and i not in avoid:
                    return i
        raise ValueError("no free message id left: a DataFlash log holds at most 256 message types")

    def _fmt_bytes(self, codec: Codec, time_us: int) -> bytes:
        lay = codec.layout
        fmt = pack_record(self._codec("FMT"), (codec.type_id, lay.length, lay.name, lay.format, lay.columns_text))
        if codec.name == "FMT":
            return fmt
        return fmt + self._fmtu_bytes(codec, time_us)

    def _fmtu_bytes(self, codec: Codec, time_us: int) -> bytes:
        lay = codec.layout
        # pymavlink 2.4.50's record-by-record reader (DFReader_binary._parse_next, used by mavlogdump) takes the
        # first FMTU field for FmtType, as in the layout before TimeUS was added. A stamp of 0..255 that happens
        # to be a defined id then makes it crash, so FMTU stamps are kept at 256 us or later. Real logs never
        # come near: logging starts long after boot.
        return pack_record(self._codec("FMTU"), (max(int(time_us), _MIN_FMTU_TIME_US), codec.type_id, lay.units,
                                                  lay.mults))

    def _write_preamble(self, time_us: int) -> None:
        fmt, fmtu, unit, mult = (self._codec(n) for n in _META_NAMES)
        pack = pack_record
        out = [pack(fmt, (FMT_ID, fmt.length, "FMT", fmt.layout.format, fmt.layout.columns_text))]
        for c in (fmtu, unit, mult):
            lay = c.layout
            out.append(pack(fmt, (c.type_id, lay.length, lay.name, lay.format, lay.columns_text)))
        out.extend(pack(unit, (time_us, ord(k), label)) for k, label in UNITS.items())
        # The firmware's multipliers are floats widened to double; reproduce that so the bytes match 4.6.2's.
        out.extend(pack(mult, (time_us, ord(k), float(np.float32(m)))) for k, m in MULTS.items())
        out.extend(self._fmtu_bytes(c, time_us) for c in (fmt, fmtu, unit, mult))
        self._announced.update(_META_NAMES)
        self._emit(b"".join(out), len(out))

    def _announce(self, codec: Codec, time_us: int) -> None:
        if codec.name not in self._announced:
            self._emit(self._fmt_bytes(codec, time_us), 2)
            self._announced.add(codec.name)

    def _emit(self, data, n_records: int) -> None:
        if self._state != "open":
            raise ValueError(f"{self.path}: the writer is not open ({self._state})")
        self._file.write(data)
        self.records_written += n_records
        self.bytes_written += len(data) if isinstance(data, (bytes, bytearray)) else data.nbytes

    def _user_codec(self, name: str) -> Codec:
        if name in _META_NAMES:
            raise ValueError(f"{name} records are written by the writer itself")
        return self._codec(name)

    def _check_open(self) -> None:
        if self._state != "open":
            raise ValueError(f"{self.path}: the writer is not open ({self._state})")

    # -- records -------------------------------------------------------------------------------------------------
    def write(self, name: str, *values) -> None:
        """Write one record.

        Parameters
        ----------
        name : str
            Message name (a key of ``layouts``).
        *values
            One value per column in layout order, TimeUS (µs since boot) first as in ArduPilot; see the module
            docstring for how each format character takes its value.
        """
        self._check_open()
        codec = self._user_codec(name)
        data = pack_record(codec, values)
        if name not in self._announced:
            self._announce(codec, int(values[0]) if codec.timed else 0)
        self._emit(data, 1)

    def write_columns(self, name: str, columns: Mapping[str, object]) -> None:
        """Write many records of one type at once, in the given row order.

        Parameters
        ----------
        name : str
            Message name.
        columns : mapping of str to array_like
            Every column of the layout, each a 1-D array of the same length or a scalar that applies to all rows
            (``a`` fields: ``(n, 32)`` or ``(32,)``).
        """
        self._check_open()
        codec = self._user_codec(name)
        mat = encode_columns(codec, columns)
        if mat.shape[0] == 0:
            return
        if name not in self._announced:
            self._announce(codec, int(record_times(codec, mat[:1])[0]) if codec.timed else 0)
        self._emit(mat, mat.shape[0])

    def write_records_interleaved(self, batches: Mapping[str, Mapping[str, object]]
                                  | Iterable[tuple[str, Mapping[str, object]]]) -> None:
        """Write records of several types merged into TimeUS order, as a real log interleaves them.

        Every batch is encoded (and validated) first, then all records are ordered by TimeUS in one stable sort
        and written in one pass; FMT+FMTU of a type new to the log go right before its first record.

        Parameters
        ----------
        batches : mapping of name to columns, or iterable of ``(name, columns)``
            Columns as for :meth:`write_columns`. The pair form allows one name several times (e.g. one BAT batch
            per instance). Records with equal TimeUS keep the order of the batches, then of the rows.
        """
        self._check_open()
        items = batches.items() if isinstance(batches, Mapping) else batches
        parts = []
        for name, columns in items:
            codec = self._user_codec(name)
            if not codec.timed:
                raise ValueError(f"{name} has no leading TimeUS field, so it cannot be merged by time")
            parts.append((codec, encode_columns(codec, columns)))
        self._write_merged(parts)

    def _write_merged(self, parts: list[tuple[Codec, np.ndarray]]) -> None:
        """Write encoded blocks (codec, (n, length) uint8) as one stream ordered by TimeUS (stable)."""
        parts = [(c, m) for c, m in parts if m.shape[0]]
        if not parts:
            return
        # Blocks of the same type (e.g. one per BAT instance) share one matrix; the sort still runs over the blocks
        # in the order given, so ties keep block order.
        groups: dict[str, int] = {}
        gmats: list[list[np.ndarray]] = []
        gcodecs: list[Codec] = []
        grows: list[int] = []
        part_group, part_row0 = [], []
        for codec, mat in parts:
            g = groups.setdefault(codec.name, len(gcodecs))
            if g == len(gcodecs):
                gcodecs.append(codec)
                gmats.append([])
                grows.append(0)
            part_group.append(g)
            part_row0.append(grows[g])
            gmats[g].append(mat)
            grows[g] += mat.shape[0]
        mats = [m[0] if len(m) == 1 else np.concatenate(m) for m in gmats]
        counts = np.array([m.shape[0] for _, m in parts], np.int64)
        times = np.concatenate([record_times(c, m) for c, m in parts])
        grp = np.repeat(np.asarray(part_group, np.int64), counts)
        row = np.arange(times.size, dtype=np.int64) - np.repeat(np.cumsum(counts) - counts, counts) \
            + np.repeat(np.asarray(part_row0, np.int64), counts)
        order = np.argsort(times, kind="stable")
        grp, row, times = grp[order], row[order], times[order]
        glen = np.array([c.length for c in gcodecs], np.int64)
        rec_len = glen[grp]
        width = int(glen.max())
        cols = np.arange(width)

        # A type new to the log gets its FMT+FMTU right before its first record here.
        cuts: dict[int, list[Codec]] = {}
        for g, codec in enumerate(gcodecs):
            if codec.name not in self._announced:
                cuts.setdefault(int(np.argmax(grp == g)), []).append(codec)
        bounds = sorted(set(range(0, order.size, _BLOCK_RECORDS)) | set(cuts) | {order.size})
        for a, b in zip(bounds[:-1], bounds[1:]):
            for codec in cuts.get(a, ()):
                self._announce(codec, int(times[a]))
            # Gather whole rows into a padded (records, width) block, then keep each row's own length: row copies
            # and one boolean compress instead of a per-byte index.
            g_blk, r_blk = grp[a:b], row[a:b]
            padded = np.empty((b - a, width), np.uint8)
            for g, mat in enumerate(mats):
                sel = np.flatnonzero(g_blk == g) if len(mats) > 1 else slice(None)
                padded[sel, :mat.shape[1]] = mat[r_blk[sel]]
            if (glen == width).all():
                self._emit(padded, b - a)
            else:
                self._emit(padded[cols < rec_len[a:b, None]], b - a)

    def buffer(self) -> "RecordBuffer":
        """A :class:`RecordBuffer` that collects records and writes them in TimeUS order on flush."""
        self._check_open()
        buf = RecordBuffer(self)
        self._buffers.append(buf)
        return buf

    # -- conveniences ------------------------------------------------------------------------------------------
    def param(self, name: str, value: float, default: float | None = None, time_us: int = 0) -> None:
        """Write a PARM record (4.6 layout ``TimeUS,Name,Value,Default``).

        Parameters
        ----------
        name : str
            Parameter name, at most 16 ASCII characters.
        value : float
            Value, stored as float32 (integer parameters too, as the firmware does).
        default : float or None
            Firmware default; None writes NaN, which is what 4.6 logs when it has no default.
        time_us : int
            TimeUS in µs since boot.
        """
        self.write("PARM", time_us, name, value, math.nan if default is None else default)

    def message(self, text: str, time_us: int) -> None:
        """Write a MSG record; text beyond 64 bytes is cut, as the firmware's fixed-size field does.

        Parameters
        ----------
        text : str
            ASCII text.
        time_us : int
            TimeUS in µs since boot.
        """
        self._check_open()
        codec = self._user_codec("MSG")
        data = pack_record(codec, (time_us, text), truncate_text=True)
        self._announce(codec, int(time_us))
        self._emit(data, 1)


class RecordBuffer:
    """Records of several types held back and written in TimeUS order.

    The simulator produces each stream at its own rate (ATT 10 Hz, BAT 10 Hz, GEN 1 Hz, ...); a real log interleaves
    them by time. Add records as they are produced, then :meth:`flush` every few seconds: everything older than
    ``until_us`` is sorted and written in one vectorised pass, the rest stays for the next flush. Values are
    validated when added. Pending records are flushed by the writer's ``close()`` and dropped by ``abort()``.
    Obtain one with :meth:`DataFlashWriter.buffer`.

    Records with equal TimeUS are written in the order they were added, with one simplification: single records
    (:meth:`add`) of different types added between two :meth:`add_columns` calls are grouped by type, in the order
    of each type's first :meth:`add`. Records of one type always keep their order.
    """

    def __init__(self, writer: DataFlashWriter):
        self._writer = writer
        self._blocks: list[tuple[Codec, np.ndarray]] = []
        self._rows: dict[str, list[bytes]] = {}
        self._n = 0

    def __len__(self) -> int:
        """Number of records waiting."""
        return self._n

    def add(self, name: str, *values) -> None:
        """Queue one record (values as for :meth:`DataFlashWriter.write`)."""
        codec = self._timed_codec(name)
        self._rows.setdefault(name, []).append(pack_record(codec, values))
        self._n += 1

    def add_columns(self, name: str, columns: Mapping[str, object]) -> None:
        """Queue many records of one type (columns as for :meth:`DataFlashWriter.write_columns`)."""
        codec = self._timed_codec(name)
        self._gather_rows()
        mat = encode_columns(codec, columns)
        if mat.shape[0]:
            self._blocks.append((codec, mat))
            self._n += mat.shape[0]

    def flush(self, until_us: int | None = None) -> int:
        """Write the queued records with TimeUS < ``until_us`` (all when None) in time order.

        Parameters
        ----------
        until_us : int or None
            Exclusive time limit in µs since boot.

        Returns
        -------
        int
            Number of records written.
        """
        self._gather_rows()
        if until_us is None:
            out, keep = self._blocks, []
        else:
            out, keep = [], []
            for codec, mat in self._blocks:
                early = record_times(codec, mat) < np.uint64(max(int(until_us), 0))
                if early.all():
                    out.append((codec, mat))
                elif early.any():
                    out.append((codec, mat[early]))
                    keep.append((codec, mat[~early]))
                else:
                    keep.append((codec, mat))
        n_out = sum(m.shape[0] for _, m in out)
        if n_out:
            self._writer._write_merged(out)
        self._blocks = keep
        self._n -= n_out
        return n_out

    def _timed_codec(self, name: str) -> Codec:
        self._writer._check_open()
        codec = self._writer._user_codec(name)
        if not codec.timed:
            raise ValueError(f"{name} has no leading TimeUS field, so it cannot be ordered by time")
        return codec

    def _gather_rows(self) -> None:
        # Single records are kept as bytes and turned into blocks lazily; the order of adds is kept per type,
        # which is all the stable time sort needs.
        for name, rows in self._rows.items():
            codec = self._writer._codecs[name]
            mat = np.frombuffer(b"".join(rows), np.uint8).reshape(-1, codec.length)
            self._blocks.append((codec, mat))
        self._rows = {}

    def _discard(self) -> None:
        self._blocks, self._rows, self._n = [], {}, 0
