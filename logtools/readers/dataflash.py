"""ArduPilot DataFlash (``.bin``) reader: bytes only, no meaning.

The layout of every message comes from the log's own FMT records (``A3 95 <id>`` + payload, no length byte, no CRC;
LOGS.md §B.5). Ids and layouts drift across firmware, so nothing here knows a message by its id.

How a log is walked, in the same way pymavlink's sequential reader walks it:

* a position that is not ``A3 95`` followed by an id whose FMT has been read is skipped one byte at a time (a record
  is decoded only after its FMT, as firmware writes them; pymavlink, which learns every FMT while opening the file,
  would turn stray ``A3 95 <id>`` bytes ahead of that id's FMT into a garbage record);
* a record whose FMT says it runs past the end of the file ends the log (a truncated last record is dropped);
* an FMT record whose format string has a character no firmware writes is not a record: scanning resumes just after
  its 3-byte header;
* a record whose FMT length disagrees with its format string is not decodable: scanning resumes after its header,
  or the log ends there when fewer than 528 bytes are left (pymavlink's end-of-log garbage rule).

The walk is vectorised: every ``A3 95`` position is a candidate, each candidate's successor is computed at once, and
only the rare places where the chain does not step to the very next candidate are followed in Python. The FMT records
that are really on the chain are found by a fixed-point iteration; a log on which that does not settle is walked by
the plain sequential loop (:func:`_walk_sequential`), which is also the reference the tests hold the fast one to.

Decoding is per message type: the rows of one layout are gathered with one fancy index over the file and viewed as a
numpy structured dtype; the scalings of the format characters ``c C e E L`` are applied as pymavlink applies them, so
values equal pymavlink's ``DFMessage`` attributes exactly. FMTU/UNIT/MULT are read after the whole pass (4.6 logs write
them lazily) and exposed as metadata; applying them is the job of :mod:`logtools.channels`.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from infra.errors import LogError
from logtools.readers.mapped import MappedFile

HEAD1 = 0xA3
HEAD2 = 0x95
FMT_ID = 0x80
FMT_LEN = 89
# pymavlink treats undecodable data within this many bytes of the end as end-of-log garbage.
_TAIL_GARBAGE_BYTES = 528

# Format character -> (numpy dtype, pymavlink scaling). 'M' is signed in pymavlink's table, so it is here too.
_FORMAT_DTYPES: dict[str, object] = {
    "a": ("<i2", (32,)), "b": "i1", "B": "u1", "g": "<f2", "h": "<i2", "H": "<u2", "i": "<i4", "I": "<u4",
    "f": "<f4", "n": "S4", "N": "S16", "Z": "S64", "c": "<i2", "C": "<u2", "e": "<i4", "E": "<u4", "L": "<i4",
    "d": "<f8", "M": "i1", "q": "<i8", "Q": "<u8",
}
_FORMAT_SCALE = {"c": 0.01, "C": 0.01, "e": 0.01, "E": 0.01, "L": 1.0e-7}
_STRING_FORMATS = frozenset("nNZ")


def _decode_text(raw: bytes) -> str:
    """Bytes of a char[] field to str as pymavlink does: UTF-8, else Latin-1, then cut at the first NUL."""
    try:
        s = raw.decode("utf-8")
    except UnicodeDecodeError:
        s = raw.decode("ISO-8859-1")
    i = s.find("\0")
    return s if i < 0 else s[:i]


def _null_term_lenient(raw: bytes) -> str:
    """FMT header strings: decoded with backslash escapes for bad bytes, then cut at the first NUL (pymavlink rule)."""
    s = raw.decode(errors="backslashreplace")
    i = s.find("\0")
    return s if i < 0 else s[:i]


@dataclass(frozen=True)
class MessageFormat:
    """One FMT definition as the log states it.

    Attributes
    ----------
    type_id : int
        Message id (0..255) in this log.
    name : str
    length : int
        Total record length in bytes including the 3-byte header.
    format : str
        Format characters, one per field.
    columns : tuple of str
        Field names, as many as the log gives (may disagree with ``format`` in a corrupt log).
    """

    type_id: int
    name: str
    length: int
    format: str
    columns: tuple[str, ...]

    @property
    def dtype(self) -> np.dtype:
        """Packed structured dtype of a whole record (header bytes first)."""
        fields = [("_hdr", "u1", (3,))]
        for i, ch in enumerate(self.format):
            spec = _FORMAT_DTYPES[ch]
            if isinstance(spec, tuple):
                fields.append((self.field_name(i), spec[0], spec[1]))
            else:
                fields.append((self.field_name(i), spec))
        return np.dtype(fields)

    def field_name(self, i: int) -> str:
        """Name of field ``i``: the logged column, or ``_f<i>`` where the log names none.

        Some real layouts repeat a name (3.8's NKF4 has two ``SV``); as in pymavlink the name means its last field and
        the earlier ones get the placeholder.
        """
        if i < len(self.columns) and self.columns[i] and self.columns[i] not in self.columns[i + 1:len(self.format)]:
            return self.columns[i]
        return f"_f{i}"

    @property
    def decodable(self) -> bool:
        """True when the format string's size matches the stated record length."""
        return self.length >= 3 and self.dtype.itemsize == self.length


def _parse_format(type_id: int, name: bytes, length: int, fmt: bytes, cols: bytes) -> MessageFormat | None:
    """Build a MessageFormat from FMT fields, or None where pymavlink's DFFormat would reject it."""
    fmt_s = _null_term_lenient(fmt)
    if any(ch not in _FORMAT_DTYPES for ch in fmt_s):
        return None
    cols_s = _null_term_lenient(cols)
    columns = tuple(cols_s.split(",")) if cols_s else ()
    return MessageFormat(type_id, _null_term_lenient(name), int(length), fmt_s, columns)


_FMT_SELF = MessageFormat(FMT_ID, "FMT", FMT_LEN, "BBnNZ", ("Type", "Length", "Name", "Format", "Columns"))


def _is_fmt_self(f: MessageFormat) -> bool:
    """Logs begin with an FMT describing FMT itself; any other layout for id 128 is refused.

    A log that redefined FMT would change how every later FMT is read. No firmware does it, so rather than follow a
    corrupt byte into reinterpreting the whole log, such a record is treated as a rejected FMT.
    """
    return (f.name, f.length, f.format, f.columns) == ("FMT", FMT_LEN, "BBnNZ", _FMT_SELF.columns)


_FMT_BODY = np.dtype([("type", "u1"), ("length", "u1"), ("name", "V4"), ("format", "V16"), ("columns", "V64")])


def _find_candidates(buf: np.ndarray, block: int = 1 << 25) -> np.ndarray:
    """Positions p of every ``A3 95`` pair with p + 3 <= len(buf), in order; scanned in blocks to bound memory."""
    n = buf.shape[0]
    out = []
    for start in range(0, max(n - 1, 0), block):
        blk = buf[start:min(start + block + 1, n)]
        first = np.flatnonzero(blk[:-1] == HEAD1)  # sparse: one byte in ~256 besides the headers
        hits = first[blk[first + 1] == HEAD2]
        if hits.size:
            out.append(hits.astype(np.int64) + start)
    if not out:
        return np.zeros(0, np.int64)
    cand = np.concatenate(out)
    return cand[cand + 3 <= n]


@dataclass
class _Walk:
    """Result of walking a log: record offsets, the format in force for each, and what was skipped."""

    offsets: np.ndarray  # int64 positions of records, in file order
    fmt_index: np.ndarray  # int32 index into ``formats`` for each record
    formats: list[MessageFormat]
    skipped_bytes: int
    truncated_tail: bool  # a record was cut by the end of the file (or undecodable garbage ended it)
    end_offset: int  # where decoding stopped


def _fmt_definitions(buf: np.ndarray, fpos: np.ndarray) -> tuple[list[MessageFormat | None], np.ndarray]:
    """Parse the FMT candidates at ``fpos`` (all with 89 bytes available). Returns formats (None = rejected), types."""
    if fpos.size == 0:
        return [], np.zeros(0, np.int64)
    rows = buf[fpos[:, None] + np.arange(3, FMT_LEN)]
    body = np.ascontiguousarray(rows).view(_FMT_BODY).reshape(-1)
    cache: dict[bytes, MessageFormat | None] = {}
    defs: list[MessageFormat | None] = []
    raw = np.ascontiguousarray(rows)
    for i in range(fpos.size):
        key = raw[i].tobytes()
        if key not in cache:
            b = body[i]
            f = _parse_format(int(b["type"]), bytes(b["name"]), int(b["length"]), bytes(b["format"]),
                              bytes(b["columns"]))
            if f is not None and f.type_id == FMT_ID and not _is_fmt_self(f):
                f = None
            cache[key] = f
        defs.append(cache[key])
    return defs, body["type"].astype(np.int64)


def _walk_vectorised(buf: np.ndarray, block: int = 1 << 25, max_rounds: int = 8, release=None) -> _Walk | None:
    """The walk, vectorised over blocks of ``block`` bytes so memory stays bounded on logs of any size.

    Within a block every candidate's successor is computed at once; the formats in force at the block's start
    are carried over from the previous one. Returns None where the FMT fixed point does not settle.
    """
    n = buf.shape[0]
    formats: list[MessageFormat] = [_FMT_SELF]
    fidx_of: dict[MessageFormat, int] = {_FMT_SELF: 0}
    in_force = np.full(256, -1, np.int64)
    in_force[FMT_ID] = 0
    offs_out: list[np.ndarray] = []
    fi_out: list[np.ndarray] = []
    covered = 0
    pos = 0
    truncated = False
    end = n
    while pos <= n - 3:
        hi = min(pos + block, n)
        cand = _find_candidates(buf[pos:min(hi + 1, n)]) + pos
        cand = cand[(cand < hi) & (cand + 3 <= n)]
        if cand.size == 0:
            pos = hi
            continue
        res = _walk_block(buf, cand, formats, fidx_of, in_force, max_rounds)
        if res is None:
            return None
        ri, rfi, rlen, resume, stopped_at = res
        if release is not None:
            release(pos, hi - pos)
        offs_out.append(cand[ri])
        fi_out.append(rfi)
        covered += int(rlen.sum())
        if stopped_at is not None:
            truncated = True
            end = stopped_at
            break
        pos = resume
    offsets = np.concatenate(offs_out) if offs_out else np.zeros(0, np.int64)
    fmt_index = np.concatenate(fi_out).astype(np.int32) if fi_out else np.zeros(0, np.int32)
    return _Walk(offsets, fmt_index, formats, max(end - covered, 0), truncated, end)


def _walk_block(buf, cand, formats, fidx_of, in_force, max_rounds):
    """Walk the candidates of one block. Updates ``formats``/``fidx_of``/``in_force`` in place.

    Returns (record candidate indexes, their format indexes, their lengths, position to resume at, stop position or
    None), or None when the FMT fixed point does not settle.
    """
    n = buf.shape[0]
    nc = cand.size
    ctype = buf[cand + 2].astype(np.int64)
    fmt_ci = np.flatnonzero((ctype == FMT_ID) & (cand + FMT_LEN <= n))
    fdefs, ftypes = _fmt_definitions(buf, cand[fmt_ci])
    fvalid = np.array([d is not None for d in fdefs], bool)
    fdef_idx = np.full(fmt_ci.size, -1, np.int64)
    for k, d in enumerate(fdefs):
        if d is None:
            continue
        if d not in fidx_of:
            fidx_of[d] = len(formats)
            formats.append(d)
        fdef_idx[k] = fidx_of[d]
    flen = np.array([f.length for f in formats], np.int64)
    fok = np.array([f.decodable for f in formats], bool)
    bad_fmt = np.zeros(nc, bool)
    bad_fmt[fmt_ci[~fvalid]] = True
    arange_c = np.arange(nc, dtype=np.int64)
    shift = np.int64(1) << 40

    on_chain_fmt = fvalid.copy()  # assumption to be checked
    for _ in range(max_rounds):
        # Format in force at each candidate: the last on-chain FMT of its type earlier in this block, else the
        # one carried in from before the block.
        use = np.flatnonzero(on_chain_fmt)
        dkey = ftypes[use] * shift + cand[fmt_ci[use]]
        order = np.argsort(dkey, kind="stable")
        dkey = dkey[order]
        ddef = fdef_idx[use][order]
        fi = in_force[ctype].copy()
        if dkey.size:
            # Only candidates up to the block's last FMT can see an in-block definition; after it, the table of
            # formats in force at that point answers directly.
            last_fmt = int(cand[fmt_ci[use]].max())
            upto = int(np.searchsorted(cand, last_fmt, side="right"))
            j = np.searchsorted(dkey, ctype[:upto] * shift + cand[:upto], side="left") - 1
            jc = np.maximum(j, 0)
            hit = (j >= 0) & ((dkey[jc] >> 40) == ctype[:upto])
            fi[:upto] = np.where(hit, ddef[jc], fi[:upto])
            after = in_force.copy()
            for k in use:  # file order: the last FMT of a type wins
                after[ftypes[k]] = fdef_idx[k]
            fi[upto:] = after[ctype[upto:]]
        fi[ctype == FMT_ID] = 0  # FMT is always known
        known = fi >= 0
        fis = np.maximum(fi, 0)
        length = np.where(known, flen[fis], 0)
        fits = cand + length <= n

        stop = known & ~fits  # truncated: ends the log
        undec = known & fits & ~fok[fis]
        stop |= undec & (n - cand - 3 < _TAIL_GARBAGE_BYTES)
        undec &= ~stop
        undec |= known & fits & bad_fmt  # a rejected FMT never ends the log
        is_rec = known & fits & ~undec & ~stop

        nxt = np.where(is_rec, cand + length, np.where(undec, cand + 3, cand + 1))
        # Successor candidate of each: nearly always the very next one; search only where it is not.
        step = arange_c + 1
        direct = np.zeros(nc, bool)
        direct[:-1] = nxt[:-1] == cand[1:]
        other = np.flatnonzero(~direct)
        step[other] = np.searchsorted(cand, nxt[other], side="left")
        step = np.where(stop, -1, step)

        # Follow the chain, jumping over runs that step to the very next candidate.
        jumps = np.flatnonzero(step != arange_c + 1)
        lo, hi = [], []
        c = 0
        last = nc - 1
        while 0 <= c < nc:
            k = np.searchsorted(jumps, c)
            e = int(jumps[k]) if k < jumps.size else nc - 1
            lo.append(c)
            hi.append(e)
            last = e
            c = int(step[e]) if k < jumps.size else nc
        marks = np.zeros(nc + 1, np.int64)
        np.add.at(marks, np.asarray(lo, np.int64), 1)
        np.add.at(marks, np.asarray(hi, np.int64) + 1, -1)
        visited = np.cumsum(marks[:-1]) > 0
        rec = visited & is_rec
        new_on_chain = rec[fmt_ci] & fvalid
        if np.array_equal(new_on_chain, on_chain_fmt):
            ri = np.flatnonzero(rec)
            for k in np.flatnonzero(new_on_chain):  # file order: the last FMT of a type wins
                in_force[ftypes[k]] = fdef_idx[k]
            stopped_at = int(cand[last]) if c < 0 else None
            return ri, fi[ri], length[ri], int(nxt[last]), stopped_at
        on_chain_fmt = new_on_chain
    return None


def _walk_sequential(buf: np.ndarray) -> _Walk:
    """The plain byte-by-byte walk (reference semantics; also the fallback of the vectorised walk)."""
    data = buf.tobytes() if not isinstance(buf, (bytes, bytearray)) else bytes(buf)
    n = len(data)
    formats: list[MessageFormat] = [_FMT_SELF]
    index_of: dict[MessageFormat, int] = {_FMT_SELF: 0}
    in_force: dict[int, int] = {FMT_ID: 0}
    offsets: list[int] = []
    fmt_index: list[int] = []
    p = 0
    covered = 0
    truncated = False
    while n - p >= 3:
        if data[p] != HEAD1 or data[p + 1] != HEAD2 or data[p + 2] not in in_force:
            p += 1
            continue
        f = formats[in_force[data[p + 2]]]
        if p + f.length > n:
            truncated = True
            break
        new_def = None
        if f.type_id == FMT_ID:
            body = data[p + 3:p + FMT_LEN]
            new_def = _parse_format(body[0], body[2:6], body[1], body[6:22], body[22:86])
            if new_def is None or (new_def.type_id == FMT_ID and not _is_fmt_self(new_def)):
                p += 3  # a rejected FMT never ends the log
                continue
        elif not f.decodable:
            if n - p - 3 < _TAIL_GARBAGE_BYTES:
                truncated = True
                break
            p += 3
            continue
        offsets.append(p)
        fmt_index.append(in_force[data[p + 2]])
        covered += f.length
        if new_def is not None and new_def.type_id != FMT_ID:
            if new_def not in index_of:
                index_of[new_def] = len(formats)
                formats.append(new_def)
            in_force[new_def.type_id] = index_of[new_def]
        p += f.length
    end = p if truncated else n
    return _Walk(np.asarray(offsets, np.int64), np.asarray(fmt_index, np.int32), formats, end - covered, truncated,
                 end)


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
    if ch in _STRING_FORMATS:
        # Decode per distinct value: strings repeat a lot (PARM names, MSG texts).
        keys = np.ascontiguousarray(col).view(f"V{col.dtype.itemsize}").reshape(-1)
        uniq, inv = np.unique(keys, return_inverse=True)
        texts = np.array([_decode_text(bytes(u)) for u in uniq], dtype=object)
        return texts[inv.reshape(-1)]
    if ch in _FORMAT_SCALE:
        return col.astype(np.float64) / (1.0 / _FORMAT_SCALE[ch])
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
        self._walk: _Walk | None = None

    # -- life cycle --------------------------------------------------------------------------------------------
    def open(self) -> "DataFlashLog":
        buf = self._map()
        walk = _walk_vectorised(buf, release=self._release_pages) if self.vectorised else None
        if walk is None:
            walk = _walk_sequential(buf)
        if walk.offsets.size == 0 or not np.any(walk.fmt_index == 0):
            self.close()
            raise LogError(self.path, "not an ArduPilot DataFlash log (no FMT records found)")
        self._walk = walk
        return self

    def __enter__(self) -> "DataFlashLog":
        return self.open() if self._walk is None else self

    # -- structure ---------------------------------------------------------------------------------------------
    @property
    def size_bytes(self) -> int:
        return int(self._buf.shape[0])

    @property
    def skipped_bytes(self) -> int:
        """Bytes between records that were not part of any record (stray bytes, junk, a dropped tail)."""
        return self._walk.skipped_bytes + (self.size_bytes - self._walk.end_offset)

    @property
    def truncated(self) -> bool:
        """True when the last record was cut by the end of the file and dropped."""
        return self._walk.truncated_tail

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

    def _used_formats(self) -> np.ndarray:
        if "_used" not in self.__dict__:
            self._used = np.flatnonzero(np.bincount(self._walk.fmt_index, minlength=len(self._walk.formats)))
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
        for f in self._walk.formats:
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
