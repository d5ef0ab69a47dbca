"""ArduPilot DataFlash (``.bin``) reader: bytes only, no meaning. The walk that finds the records and their FMT
layouts is :mod:`logtools.readers.dataflash_walk`; this module decodes them.

Decoding is per message type: the rows of one layout are gathered with one fancy index over the file and viewed as a
numpy structured dtype; the scalings of the format characters ``c C e E L`` (:data:`infra.dataflash.FORMAT_CHARS`)
are applied as pymavlink applies them, so values equal pymavlink's ``DFMessage`` attributes exactly. FMTU/UNIT/MULT
are read after the whole pass (4.6 logs write them lazily) and exposed as metadata; applying them is the job of
:mod:`logtools.channels`.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from infra.dataflash import FMT_ID, FORMAT_CHARS, STRING_FORMATS
from infra.errors import LogError
from logtools.readers.dataflash_walk import MessageFormat, Walk, walk_sequential, walk_vectorised
from logtools.readers.mapped import MappedFile

# A step back of the boot clock larger than this, in the most frequent timed message, is a new boot session rather
# than jitter (s). Records of one type are written in time order; a reboot restarts the clock near zero.
BOOT_BACKSTEP_S = 1.0
# The clock is looked at on about this many records of that message first, then at full resolution where it stepped
# back (each sample costs a page of the file read again, which the walk has let go).
CLOCK_SAMPLES = 1 << 12
# Columns that say which instance a record is of (EKF core, battery, sensor): such a message runs one clock per
# instance and a writer may well put one instance's records after another's, so it is the clock reference only
# when nothing else is timed.
INSTANCE_COLUMNS = frozenset({"C", "I", "Inst", "Instance", "Core"})


def _decode_text(raw: bytes) -> str:
    """Bytes of a char[] field to str as pymavlink does: UTF-8, else Latin-1, then cut at the first NUL."""
    try:
        s = raw.decode("utf-8")
    except UnicodeDecodeError:
        s = raw.decode("ISO-8859-1")
    i = s.find("\0")
    return s if i < 0 else s[:i]


def _gather_records(buf: np.ndarray, f: MessageFormat, offs: np.ndarray, release=None,
                    span: int = 1 << 26) -> np.ndarray:
    """The records at ``offs`` as a structured array of layout ``f``.

    Rows are gathered through an overlapping strided view of the file: one fancy index along axis 0 copies a whole
    record per offset, about 20x faster than indexing every byte, and one pass serves every field of the type.
    The gather goes through the file in spans of ``span`` bytes, handing each span to ``release`` so that the
    pages read do not pile up in memory on a large log (even a 1 Hz message touches every page of a log).
    """
    view = np.lib.stride_tricks.as_strided(buf, shape=(buf.shape[0] - f.length + 1, f.length), strides=(1, 1),
                                           writeable=False)
    out = np.empty((offs.size, f.length), np.uint8)
    if offs.size == 0:
        return out.view(f.dtype).reshape(-1)
    cuts = np.searchsorted(offs, np.arange(int(offs[0]) + span, int(offs[-1]) + 1, span))
    for a, b in zip(np.concatenate([[0], cuts]), np.concatenate([cuts, [offs.size]])):
        if b > a:
            out[a:b] = view[offs[a:b]]
            if release is not None:
                release(int(offs[a]), int(offs[b - 1] - offs[a]) + f.length)
    return out.view(f.dtype).reshape(-1)


def _field_values(rec: np.ndarray, f: MessageFormat, i: int) -> np.ndarray:
    """Field ``i`` of gathered records, as pymavlink gives it (``c C e E L`` scaled, text decoded)."""
    key = f.field_name(i)
    col = rec[key]
    ch = f.format[i]
    if ch == "Z" and f.name == "FILE":
        # FILE records carry file contents: bytes, kept whole (as pymavlink gives them).
        return np.array([bytes(v) for v in np.ascontiguousarray(col).view(f"V{col.dtype.itemsize}").reshape(-1)],
                        dtype=object)
    if ch in STRING_FORMATS:
        # Decode per distinct value: strings repeat a lot (PARM names, MSG texts).
        keys = np.ascontiguousarray(col).view(f"V{col.dtype.itemsize}").reshape(-1)
        uniq, inv = np.unique(keys, return_inverse=True)
        texts = np.array([_decode_text(bytes(u)) for u in uniq], dtype=object)
        return texts[inv.reshape(-1)]
    scale = FORMAT_CHARS[ch].scale
    if scale != 1.0:
        # pymavlink divides by 1/mul (mul 0.01 or 1e-7), which is exactly 100.0 or 1e7 in binary64: the division by
        # the stored scale is the same operation bit for bit (a multiplication by 0.01 would not be).
        return col.astype(np.float64) / scale
    return np.ascontiguousarray(col)


class _LazyColumns(Mapping):
    """Field name -> values, decoded on first access from one or more layouts of a message (then cached)."""

    def __init__(self, buf, parts: list[tuple[MessageFormat, np.ndarray]], order: np.ndarray | None, release=None,
                 fields=None):
        self._buf = buf
        self._release = release
        self._eager = None if fields is None else list(fields)
        self._parts = parts
        self._order = order
        names = [[p[0].field_name(i) for i in range(len(p[0].format))] for p in parts]
        self._names = [n for n in names[0] if all(n in other for other in names[1:])]
        self._cache: dict[str, np.ndarray] = {}
        self._records: list[np.ndarray] | None = None

    def __getitem__(self, key: str) -> np.ndarray:
        if key not in self._cache:
            if key not in self._names:
                raise KeyError(key)
            records = self._records
            if records is None:
                records = [_gather_records(self._buf, f, offs, self._release) for f, offs in self._parts]
            wanted = [key] if self._eager is None else [key] + [k for k in self._eager
                                                             if k in self._names and k not in self._cache]
            for k in wanted:
                vals = []
                for (f, offs), rec in zip(self._parts, records):
                    i = [f.field_name(j) for j in range(len(f.format))].index(k)
                    vals.append(_field_values(rec, f, i))
                v = vals[0] if len(vals) == 1 else np.concatenate(vals)
                self._cache[k] = v if self._order is None else v[self._order]
            # With a declared field list the gathered records are not kept: memory stays at the columns used.
            self._records = None if self._eager is not None else records
        return self._cache[key]

    def __contains__(self, key) -> bool:
        return key in self._names

    def __iter__(self):
        return iter(self._names)

    def __len__(self) -> int:
        return len(self._names)


@dataclass(frozen=True)
class Session:
    """One boot session of a DataFlash file: a contiguous run of its records (one flight log, when several logs were
    concatenated into one file).

    ``index`` counts from 1; ``records`` is the half-open range of record numbers in file order, ``start_offset`` and
    ``end_offset`` the byte range; ``start_s``/``end_s`` the boot clock of the session's most frequent timed message
    (None when it has none); ``cause``: ``"start of file"``, ``"new header"`` (an FMT record describing FMT after
    data records, as every log begins) or ``"time went back"`` (the boot clock stepped back by more than
    :data:`BOOT_BACKSTEP_S`).
    """

    index: int
    records: tuple[int, int]
    start_offset: int
    end_offset: int
    start_s: float | None
    end_s: float | None
    cause: str

    @property
    def duration_s(self) -> float:
        return 0.0 if self.start_s is None else float(self.end_s - self.start_s)


def _time_field(f: MessageFormat) -> tuple[str, float] | None:
    """The boot-clock field of a layout and its scale to seconds: TimeUS, else TimeMS (as the channels read it)."""
    names = [f.field_name(i) for i in range(len(f.format))]
    for name, scale, chars in (("TimeUS", 1e-6, "QqIi"), ("TimeMS", 1e-3, "IiQq")):
        if name in names and f.format[names.index(name)] in chars:
            return name, scale
    return None


def _gather_field(buf: np.ndarray, f: MessageFormat, offs: np.ndarray, name: str) -> np.ndarray:
    """One numeric field of the records at ``offs``, copying only its bytes (not whole records)."""
    dt = f.dtype.fields[name]
    width = dt[0].itemsize
    view = np.lib.stride_tricks.as_strided(buf, shape=(buf.shape[0] - width + 1, width), strides=(1, 1),
                                           writeable=False)
    return view[offs + dt[1]].reshape(-1).view(dt[0].newbyteorder("<")).astype(np.float64)


@dataclass
class MessageTable:
    """All records of one message name with one layout: columns as numpy arrays in file order.

    ``columns`` maps field name to values as pymavlink gives them (``c C e E L`` scaled; strings decoded).
    ``offsets`` are the byte offsets of the records in the file.
    """

    name: str
    format: MessageFormat
    offsets: np.ndarray
    columns: Mapping[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.offsets.size)


class DataFlashLog(MappedFile):
    """An opened ``.bin`` log. Nothing is read until :meth:`open` is called (constructors do no I/O).

    Parameters
    ----------
    path : str or os.PathLike
    vectorised : bool
        Use the vectorised walk (default). False forces the sequential reference walk.
    """

    def __init__(self, path: str | os.PathLike, vectorised: bool = True):
        super().__init__(path)
        self.vectorised = vectorised
        self._walk: Walk | None = None
        self._file_walk: Walk | None = None   # the whole file's, when one session is selected
        self._sessions: list[Session] | None = None
        self.session: int | None = None      # the selected session (1-based), None: every record of the file

    # -- life cycle --------------------------------------------------------------------------------------------
    def open(self) -> "DataFlashLog":
        buf = self._map()
        walk = walk_vectorised(buf, release=self._release_pages) if self.vectorised else None
        if walk is None:
            walk = walk_sequential(buf)
        if walk.offsets.size == 0 or not np.any(walk.fmt_index == 0):
            self.close()
            raise LogError(self.path, "not an ArduPilot DataFlash log (no FMT records found)")
        self._walk = walk
        self._file_walk = walk
        return self

    def __enter__(self) -> "DataFlashLog":
        return self.open() if self._walk is None else self

    # -- structure ---------------------------------------------------------------------------------------------
    @property
    def size_bytes(self) -> int:
        return int(self._buf.shape[0])

    @property
    def skipped_bytes(self) -> int:
        """Bytes between records that were not part of any record (stray bytes, junk, a dropped tail), in the
        whole file."""
        return self._file_walk.skipped_bytes + (self.size_bytes - self._file_walk.end_offset)

    @property
    def truncated(self) -> bool:
        """True when the last record of the file was cut by the end of the file and dropped."""
        return self._file_walk.truncated_tail

    # -- boot sessions -----------------------------------------------------------------------------------------
    def sessions(self) -> list[Session]:
        """The boot sessions of the whole file, in file order (one for a plain log).

        A session begins at the start of the file, at an FMT record describing FMT that follows data records (a new
        log's header: concatenated downloads), or where the boot clock of the session's most frequent timed message
        (without an instance column, :data:`INSTANCE_COLUMNS`) steps back by more than :data:`BOOT_BACKSTEP_S` (a
        new boot whose header was lost). Each session's records
        are decoded with the FMT layouts in force where they are, i.e. their own log's.
        """
        if self._sessions is None:
            self._sessions = self._find_sessions()
        return self._sessions

    def _reference(self, a: int, b: int) -> np.ndarray | None:
        """Record numbers of the most frequent timed message among records ``a:b``, one without an instance column
        if there is one (None: no timed message)."""
        w = self._file_walk
        fi = w.fmt_index[a:b]
        if a == 0 and b == int(w.fmt_index.size) and self._walk is w:  # the whole file: the decoder's counts
            cnt = self._format_counts()
        else:
            cnt = np.bincount(fi, minlength=len(w.formats))
        per_name: dict[str, list[int]] = {}
        single: set[str] = set()
        for i in np.flatnonzero(cnt):
            f = w.formats[int(i)]
            if int(i) != 0 and _time_field(f) is not None:
                per_name.setdefault(f.name, []).append(int(i))
                if not INSTANCE_COLUMNS.intersection(f.columns):
                    single.add(f.name)
        if not per_name:
            return None
        name = max(single or per_name, key=lambda k: (sum(int(cnt[i]) for i in per_name[k]), k))
        fis = per_name[name]
        rec = np.flatnonzero(fi == fis[0]) if len(fis) == 1 else np.flatnonzero(np.isin(fi, fis))
        return rec + a

    def _times(self, rec: np.ndarray) -> np.ndarray:
        """Boot times (s) of the timed records ``rec`` (record numbers)."""
        w = self._file_walk
        fi = w.fmt_index[rec]
        out = np.empty(rec.size)
        for i in np.flatnonzero(np.bincount(fi)).tolist():
            f = w.formats[i]
            sel = fi == i
            field, scale = _time_field(f)
            out[sel] = _gather_field(self._buf, f, w.offsets[rec[sel]], field) * scale
        return out

    def _clock_steps_back(self, rec: np.ndarray) -> list[int]:
        """Positions k in ``rec`` where the boot clock steps back by more than BOOT_BACKSTEP_S from rec[k-1] to
        rec[k]. Looked for on every n-th record first (a reboot shows across any stride shorter than the new
        session), then at full resolution between the two samples around each step."""
        step = max(1, -(-rec.size // CLOCK_SAMPLES))
        pick = np.arange(0, rec.size, step)
        if rec.size and pick[-1] != rec.size - 1:
            pick = np.r_[pick, rec.size - 1]
        t = self._times(rec[pick])
        out = []
        for k in np.flatnonzero(np.diff(t) < -BOOT_BACKSTEP_S).tolist():
            lo, hi = int(pick[k]), int(pick[k + 1])
            tt = t[k:k + 2] if hi == lo + 1 else self._times(rec[lo:hi + 1])
            out.extend(lo + 1 + j for j in np.flatnonzero(np.diff(tt) < -BOOT_BACKSTEP_S).tolist())
        return out

    def _find_sessions(self) -> list[Session]:
        w = self._file_walk
        offs, fi = w.offsets, w.fmt_index
        n = int(offs.size)
        fmt_rec = np.flatnonzero(fi == 0)
        fmt_self = fmt_rec[self._buf[offs[fmt_rec] + 3] == FMT_ID] if fmt_rec.size else fmt_rec
        cuts, causes = [0], ["start of file"]
        if fmt_self.size > 1:
            data_before = np.cumsum(fi != 0)  # data (non-FMT) records up to and including each
            for i in fmt_self.tolist():
                a = cuts[-1]
                if i > a and data_before[i - 1] - (data_before[a - 1] if a > 0 else 0) > 0:
                    cuts.append(i)
                    causes.append("new header")
        pieces = []
        for a, b, cause in zip(cuts, cuts[1:] + [n], causes):
            rec = self._reference(a, b)
            if rec is not None:
                for k in self._clock_steps_back(rec):
                    cut = int(rec[k - 1]) + 1  # just after the old clock's last record
                    pieces.append((a, cut, cause))
                    a, cause = cut, "time went back"
            pieces.append((a, b, cause))
        out = []
        for k, (a, b, cause) in enumerate(pieces):
            rec = self._reference(a, b) if len(pieces) > 1 else rec
            t0 = t1 = None
            if rec is not None and rec.size:
                t0, t1 = (float(v) for v in self._times(rec[[0, -1]]))  # one message's records: in time order
            end = int(offs[b]) if b < n else int(w.end_offset)
            out.append(Session(k + 1, (a, b), int(offs[a]) if a < n else end, end, t0, t1, cause))
        return out

    def longest_session(self) -> int:
        """The index (1-based) of the longest session by boot-clock span (the first of equals)."""
        ss = self.sessions()
        return max(ss, key=lambda s: (s.duration_s, -s.index)).index

    def select_session(self, index: int | None) -> "DataFlashLog":
        """Restrict every read, count and unit lookup to session ``index`` (1-based; None: the whole file again).
        IndexError when there is no such session."""
        if index is None:
            walk = self._file_walk
        else:
            ss = self.sessions()
            if not 1 <= index <= len(ss):
                raise IndexError(index)
            a, b = ss[index - 1].records
            w = self._file_walk
            walk = w if (a, b) == (0, int(w.offsets.size)) else Walk(w.offsets[a:b], w.fmt_index[a:b], w.formats,
                                                                      w.skipped_bytes, w.truncated_tail, w.end_offset)
        self._walk = walk
        self.session = index
        for k in ("_offs_cache", "_used", "_fcounts"):
            self.__dict__.pop(k, None)
        return self

    def formats_by_name(self) -> dict[str, list[MessageFormat]]:
        """Every layout used by at least one record, per message name, in order of first use."""
        out: dict[str, list[MessageFormat]] = {}
        for i in np.flatnonzero(np.bincount(self._walk.fmt_index, minlength=len(self._walk.formats))):
            f = self._walk.formats[int(i)]
            out.setdefault(f.name, []).append(f)
        return out

    def counts(self) -> dict[str, int]:
        """Number of records per message name (as pymavlink counts when iterating the whole log)."""
        cnt = np.bincount(self._walk.fmt_index, minlength=len(self._walk.formats))
        out: dict[str, int] = {}
        for i in np.flatnonzero(cnt):
            c = cnt[i]
            name = self._walk.formats[int(i)].name
            out[name] = out.get(name, 0) + int(c)
        return dict(sorted(out.items()))

    def names(self) -> list[str]:
        return list(self.counts())

    # -- decoding ----------------------------------------------------------------------------------------------
    def _offsets_of(self, fi: int) -> np.ndarray:
        cache = self.__dict__.setdefault("_offs_cache", {})
        if fi not in cache:
            cache[fi] = self._walk.offsets[self._walk.fmt_index == fi]
        return cache[fi]

    def _format_counts(self) -> np.ndarray:
        """Records per layout (index into the walk's formats) of the records read."""
        if "_fcounts" not in self.__dict__:
            self._fcounts = np.bincount(self._walk.fmt_index, minlength=len(self._walk.formats))
        return self._fcounts

    def _used_formats(self) -> np.ndarray:
        if "_used" not in self.__dict__:
            self._used = np.flatnonzero(self._format_counts())
        return self._used

    def _tables_for(self, name: str, fields=None) -> list[MessageTable]:
        out = []
        for fi in self._used_formats():
            f = self._walk.formats[int(fi)]
            if f.name == name:
                offs = self._offsets_of(int(fi))
                out.append(MessageTable(f.name, f, offs, _LazyColumns(self._buf, [(f, offs)], None,
                                                                           self._release_pages, fields)))
        out.sort(key=lambda t: int(t.offsets[0]))
        return out

    def read(self, name: str, fields=None) -> MessageTable | None:
        """All records of ``name`` as one table, or None when the log has none.

        Columns are decoded when first looked at, so a caller pays only for the fields it uses. Where a log
        redefines a message with another layout (replayed or appended logs), the columns common to all layouts are
        kept and the table's ``format`` is the first layout.
        """
        tables = self._tables_for(name)
        if not tables:
            return None
        if len(tables) == 1:
            return tables[0]
        offs = np.concatenate([t.offsets for t in tables])
        order = np.argsort(offs, kind="stable")
        parts = [(t.format, t.offsets) for t in tables]
        return MessageTable(name, tables[0].format, offs[order], _LazyColumns(self._buf, parts, order, self._release_pages,
                                                                         fields))

    def records(self):
        """Every record in file order as ``(offset, name, {field: value})`` (slow; for tests and dumps)."""
        tables = []
        for name in self.names():
            tables.extend(self._tables_for(name))
        items = []
        for t in tables:
            cols = list(t.columns.items())
            for r in range(len(t)):
                items.append((int(t.offsets[r]), t.name, {k: v[r] for k, v in cols}))
        items.sort(key=lambda x: x[0])
        return items

    # -- units -------------------------------------------------------------------------------------------------
    def units(self) -> dict[str, dict[str, tuple[str | None, float | None]]]:
        """Per message name, per field: (unit label, multiplier) as the log's FMTU/UNIT/MULT state them.

        Multiplier None means the log gives none (``-``, or no FMTU at all). Resolved after the whole log is walked,
        because firmware 4.6 writes UNIT and MULT after many data records.
        """
        unit_lookup: dict[str, str] = {}
        mult_lookup: dict[str, float] = {}
        t = self.read("UNIT")
        if t is not None and "Id" in t.columns and "Label" in t.columns:
            for i, lab in zip(t.columns["Id"], t.columns["Label"]):
                unit_lookup[chr(int(i) & 0xFF)] = lab
        t = self.read("MULT")
        if t is not None and "Id" in t.columns and "Mult" in t.columns:
            for i, m in zip(t.columns["Id"], t.columns["Mult"]):
                mult_lookup[chr(int(i) & 0xFF)] = float("%.7g" % m)
        out: dict[str, dict[str, tuple[str | None, float | None]]] = {}
        t = self.read("FMTU")
        if t is None or "FmtType" not in t.columns:
            return out
        by_id: dict[int, MessageFormat] = {}
        defined = None
        if self.session is not None:
            # A session's own layouts only (another log in the file may give its ids to other messages): those its
            # records use, then those its FMT records define.
            for i in self._used_formats():
                f = self._walk.formats[int(i)]
                by_id.setdefault(f.type_id, f)
            fmt = self.read("FMT")
            c = fmt.columns if fmt is not None else {}
            defined = {(int(t), n, int(ln), fm, tuple(cs.split(",")) if cs else ())
                       for t, n, ln, fm, cs in zip(*(c.get(k, []) for k in ("Type", "Name", "Length", "Format",
                                                                             "Columns")))}
        for f in self._walk.formats:
            if defined is None or (f.type_id, f.name, f.length, f.format, f.columns) in defined:
                by_id.setdefault(f.type_id, f)
        for ftype, uids, mids in zip(t.columns["FmtType"], t.columns.get("UnitIds", []),
                                     t.columns.get("MultIds", [])):
            f = by_id.get(int(ftype))
            if f is None:
                continue
            fields = {}
            for i, col in enumerate(f.columns):
                u = unit_lookup.get(uids[i]) if i < len(uids) else None
                m = mult_lookup.get(mids[i]) if i < len(mids) else None
                if m == 0.0:
                    m = None
                fields[col] = (u, m)
            out[f.name] = fields
        return out


def open_dataflash(path: str | os.PathLike) -> DataFlashLog:
    """Open and walk a DataFlash log; raises :class:`LogError` for anything that is not one."""
    return DataFlashLog(path).open()
