"""Where the records of an ArduPilot DataFlash (``.bin``) log are: the walk over its bytes, and the FMT layouts
in force. Bytes only, no meaning; decoding the records is :mod:`logtools.readers.dataflash`.

The layout of every message comes from the log's own FMT records (``A3 95 <id>`` + payload, no length byte, no CRC;
LOGS.md §B.5; the framing constants and format characters are :mod:`infra.dataflash`'s). Ids and layouts drift
across firmware, so nothing here knows a message by its id.

How a log is walked, in the same way pymavlink's sequential reader walks it:

* a position that is not ``A3 95`` followed by an id whose FMT has been read is skipped one byte at a time (a record
  is decoded only after its FMT, as firmware writes them; pymavlink, which learns every FMT while opening the file,
  would turn stray ``A3 95 <id>`` bytes ahead of that id's FMT into a garbage record);
* a record whose FMT says it runs past the end of the file ends the log (a truncated last record is dropped);
* an FMT record whose format string has a character no firmware writes is not a record: scanning resumes just after
  its 3-byte header;
* a record whose FMT length disagrees with its format string is not decodable: scanning resumes after its header,
  or the log ends there when fewer than 528 bytes are left (pymavlink's end-of-log garbage rule).

The walk is vectorised (:func:`walk_vectorised`): every ``A3 95`` position is a candidate, each candidate's successor
is computed at once, and only the rare places where the chain does not step to the very next candidate are followed
in Python. The FMT records that are really on the chain are found by a fixed-point iteration; a log on which that
does not settle is walked by the plain sequential loop (:func:`walk_sequential`), which is also the reference the
tests hold the fast one to.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from infra.dataflash import FMT_COLUMNS, FMT_FORMAT, FMT_ID, FMT_LEN, FORMAT_CHARS, HEAD1, HEAD2

# pymavlink treats undecodable data within this many bytes of the end as end-of-log garbage.
_TAIL_GARBAGE_BYTES = 528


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
            spec = FORMAT_CHARS[ch].read_dtype     # M as a signed byte, as pymavlink reads it (the M rule)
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
    if any(ch not in FORMAT_CHARS for ch in fmt_s):
        return None
    cols_s = _null_term_lenient(cols)
    columns = tuple(cols_s.split(",")) if cols_s else ()
    return MessageFormat(type_id, _null_term_lenient(name), int(length), fmt_s, columns)


_FMT_SELF = MessageFormat(FMT_ID, "FMT", FMT_LEN, FMT_FORMAT, FMT_COLUMNS)


# The FMT of FMT as the DataFlash library of the ArduCopter 3.1 era wrote it: the same 89-byte "BBnNZ" layout, with
# four column names for its five fields (the last, Columns, unnamed; pymavlink's text-log reader knows this variant).
_FMT_COLUMNS_OLD = FMT_COLUMNS[:4]


def _is_fmt_self(f: MessageFormat) -> bool:
    """Logs begin with an FMT describing FMT itself; any other layout for id 128 is refused.

    A log that redefined FMT would change how every later FMT is read. No firmware does it, so rather than follow a
    corrupt byte into reinterpreting the whole log, such a record is treated as a rejected FMT. The older FMT of FMT
    (same layout, the Columns field unnamed) is a valid record and describes the same layout: later FMT records are
    read with the full one.
    """
    return ((f.name, f.length, f.format) == ("FMT", FMT_LEN, FMT_FORMAT)
            and f.columns in (FMT_COLUMNS, _FMT_COLUMNS_OLD))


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
class Walk:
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
            if f is not None and f.type_id == FMT_ID:
                f = _FMT_SELF if _is_fmt_self(f) else None
            cache[key] = f
        defs.append(cache[key])
    return defs, body["type"].astype(np.int64)


def walk_vectorised(buf: np.ndarray, block: int = 1 << 25, max_rounds: int = 8, release=None) -> Walk | None:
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
    return Walk(offsets, fmt_index, formats, max(end - covered, 0), truncated, end)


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


def walk_sequential(buf: np.ndarray) -> Walk:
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
    return Walk(np.asarray(offsets, np.int64), np.asarray(fmt_index, np.int32), formats, end - covered, truncated,
                 end)
