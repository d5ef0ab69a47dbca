"""MAVLink telemetry log (``.tlog``) reader: bytes only, no meaning, vectorised with numpy.

A ``.tlog`` is a plain sequence of records, each an 8-byte big-endian UNIX time in microseconds followed by one raw
MAVLink frame exactly as it crossed the link (LOGS.md §B.4). There is no file header. Two frame layouts occur::

    v1: FE len seq sys comp id                       payload[len] crc_lo crc_hi
    v2: FD len incompat compat seq sys comp id0 id1 id2 payload[len] crc_lo crc_hi [13-byte signature if incompat & 1]

How the log is walked (the same rules as pymavlink's ``mavutil`` tlog reader where that reader is well defined):

* A record is *in sync* when the walk arrives at it by stepping over the previous record (or it is the start of the
  file). An in-sync record whose byte 8 is a frame marker and whose frame fits in the file is consumed whole, using its
  own length byte, whether or not its CRC is good: a damaged byte inside a real frame must not cost the frames after
  it. pymavlink does the same (it reports such a frame as ``BAD_DATA`` and carries on after it).
* Consumed frames with a bad CRC, an unknown message id (no CRC can be checked without the id's ``crc_extra``) or
  incompatibility flags other than "signed" are counted in :attr:`TlogLog.bad_frames` and dropped, as is an in-sync
  frame cut by the end of the file.
* Where the walk lands on bytes that are not a frame (no marker, or a frame running past the end of the file) it has
  lost sync. It then tries the following positions one byte at a time and resumes at the first one holding a
  complete frame with a known id and a good CRC. (pymavlink resynchronises differently: it takes the next 8 bytes of
  the stream as a timestamp whatever they are, which can misplace the frames after the damage; our rule only accepts
  a frame the CRC vouches for.)
* pymavlink 2.4.50 also loses sync on a MAVLink 1 frame shorter than 12 bytes right after a MAVLink 2 frame (it reads
  at least 12 bytes there, taking the next record's first timestamp byte), and its mmap index leaves bytes in the
  parser that can spoil the first message. This reader has neither effect; the fixture logs trigger neither.

The walk is vectorised. Every position whose byte 8 is ``FE``/``FD`` is a candidate record start, and for all of them
the successor ``start + 8 + frame length`` is computed at once. Candidates that look like real records (their
timestamp shares its top 16 bits, which turn over once in 8.9 years, with many other candidates, and their successor
is a candidate too) are kept, and the chain from the start of the file only needs Python where it does not step to
the very next kept candidate: at false candidates inside payloads, at damage, and at records the filter missed. The filter only decides
what is fast; every step of the chain is still taken from the bytes themselves, and :func:`_walk_sequential` states the
same rules one byte at a time for the tests to hold the fast walk to.

CRC checking and decoding work on groups of frames at once. The CRC (CRC-16/MCRF4XX, also called X.25: over the frame
after its marker, then the message's ``crc_extra`` byte) runs over all frames of one length together, two bytes per
numpy step through a 65536-entry table. Decoding copies the payloads of one message id into records of a packed
structured dtype built from pymavlink's generated dialect module (``unpacker`` format, ``ordered_fieldnames``,
``fieldtypes``), zero-padded where MAVLink 2 dropped trailing zero bytes, so nothing here states the layout of any
message by hand. MAVLink has no scaled wire types (unlike DataFlash's ``c``/``L``...), so the columns are the raw wire
values, exactly as pymavlink gives them: ``lat`` in degE7, ``voltage_battery`` in mV, and so on.
"""

from __future__ import annotations

import functools
import importlib
import os
import re
from dataclasses import dataclass, field

import numpy as np

from infra.errors import LogError
from logtools.readers.mapped import MappedFile

MARKER_V1 = 0xFE
MARKER_V2 = 0xFD
TIME_BYTES = 8  # big-endian uint64 UNIX time, µs, before every frame
HEADER_V1 = 6  # marker, len, seq, sysid, compid, msgid
HEADER_V2 = 10  # marker, len, incompat, compat, seq, sysid, compid, msgid (3 bytes)
CRC_BYTES = 2
SIGNATURE_BYTES = 13  # link id, 6-byte timestamp, 6-byte signature
IFLAG_SIGNED = 0x01
# A file is taken for a tlog only if the records the walk steps over cover at least this share of its bytes: random
# data or another format can hold a frame that passes the 16-bit CRC by chance, but never long chains of them.
MIN_COVERED_FRACTION = 0.5
# Timestamp prefixes (top 16 bits) shared by at least this share of the candidates are treated as "real" (fast path).
_POPULAR_PREFIX_SHARE = 0.01
_SCAN_BLOCK = 1 << 18  # bytes per step of the marker scan (temporaries stay in cache)
_CRC_SEGMENT = 65536  # frames per CRC batch (a few MB of file)


# -- CRC-16/MCRF4XX tables --------------------------------------------------------------------------------------------
def _crc_table(bits: int) -> np.ndarray:
    """Register after shifting ``bits`` input bits through the reflected 0x8408 polynomial, for every start value.

    With a 16-bit register, feeding a 16-bit word is the same as XORing it into the register and shifting 16 times,
    so ``T16[crc ^ word]`` advances the CRC by two bytes and ``(crc >> 8) ^ T8[(crc ^ byte) & 0xFF]`` by one.
    """
    x = np.arange(1 << bits, dtype=np.uint32)
    for _ in range(bits):
        x = np.where(x & 1, (x >> 1) ^ 0x8408, x >> 1)
    return x.astype(np.uint16)


_T8 = _crc_table(8)
_T16 = _crc_table(16)


def crc16_mcrf4xx(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/MCRF4XX of ``data`` one byte at a time (scalar helper; the reader itself uses the vectorised form)."""
    for b in data:
        crc = (crc >> 8) ^ int(_T8[(crc ^ b) & 0xFF])
    return crc


# -- dialect metadata -------------------------------------------------------------------------------------------------
_STRUCT_TO_NUMPY = {"b": "i1", "B": "u1", "h": "<i2", "H": "<u2", "i": "<i4", "I": "<u4", "q": "<i8", "Q": "<u8",
                    "f": "<f4", "d": "<f8"}


@dataclass(frozen=True)
class MessageLayout:
    """Wire layout of one MAVLink message, as pymavlink's generated class gives it.

    Attributes
    ----------
    msgid : int
    name : str
    crc_extra : int
        Seed byte appended to the CRC input (a hash of the message definition).
    payload_length : int
        Full payload length in bytes, extensions included (``unpacker.size``).
    dtype : numpy.dtype
        Packed little-endian structured dtype of the full payload, fields in wire order named as
        ``ordered_fieldnames``.
    fieldnames : tuple of str
        Field names in definition (XML) order, the order of pymavlink's ``to_dict()``.
    char_fields : frozenset of str
        Fields of type ``char[N]``, which pymavlink turns into ``str``.
    """

    msgid: int
    name: str
    crc_extra: int
    payload_length: int
    dtype: np.dtype
    fieldnames: tuple[str, ...]
    char_fields: frozenset[str]


def _layout_of(cls) -> MessageLayout:
    """Build a MessageLayout from a pymavlink message class (wire order and sizes come from its ``unpacker``)."""
    fmt = cls.unpacker.format
    fmt = fmt.decode() if isinstance(fmt, bytes) else fmt
    items = re.findall(r"(\d*)([a-zA-Z?])", fmt.lstrip("<>=!@"))
    names = list(cls.ordered_fieldnames)
    if len(items) != len(names):
        raise ValueError(f"{cls.msgname}: {len(items)} struct items for {len(names)} fields")
    fields = []
    for (count, code), fname in zip(items, names):
        n = int(count) if count else 1
        if code in "sc":  # char[N], and a lone char (only the test dialects have one)
            fields.append((fname, f"S{n}"))
        elif code in _STRUCT_TO_NUMPY:
            fields.append((fname, _STRUCT_TO_NUMPY[code], (n,)) if count else (fname, _STRUCT_TO_NUMPY[code]))
        else:
            raise ValueError(f"{cls.msgname}: struct code {code!r} has no numpy equivalent")
    dt = np.dtype(fields)
    if dt.itemsize != cls.unpacker.size:
        raise ValueError(f"{cls.msgname}: dtype of {dt.itemsize} bytes for a {cls.unpacker.size}-byte payload")
    chars = frozenset(n for n, t in zip(cls.fieldnames, cls.fieldtypes) if t == "char")
    return MessageLayout(int(cls.id), cls.msgname, int(cls.crc_extra), int(cls.unpacker.size), dt,
                         tuple(cls.fieldnames), chars)


class Dialect:
    """The message set of one pymavlink dialect (MAVLink 2 generation, which also describes every MAVLink 1 frame).

    Parameters
    ----------
    name : str
        Module name under ``pymavlink.dialects.v20``, e.g. ``"ardupilotmega"``.
    """

    def __init__(self, name: str):
        try:
            self.module = importlib.import_module(f"pymavlink.dialects.v20.{name}")
        except ImportError:
            raise LogError(None, f"unknown MAVLink dialect {name!r}") from None
        self.name = name
        self.classes = dict(self.module.mavlink_map)
        self.id_of = {cls.msgname: int(mid) for mid, cls in self.classes.items()}
        ids = np.array(sorted(self.classes), dtype=np.int64)
        self.max_id = int(ids[-1]) if ids.size else -1
        # Lookup tables indexed by message id: crc_extra (-1 = unknown id). Ids reach 2**24 in principle, but
        # dialects stop far below, so a table up to the largest known id is small.
        self.ids = ids
        self.crc_extra = np.full(self.max_id + 2, -1, dtype=np.int32)
        self.code = np.full(self.max_id + 2, -1, dtype=np.int32)  # message id -> index into ``ids``
        for mid, cls in self.classes.items():
            self.crc_extra[mid] = cls.crc_extra
        self.code[ids] = np.arange(ids.size, dtype=np.int32)
        self._layouts: dict[int, MessageLayout] = {}

    def layout(self, msgid: int) -> MessageLayout:
        lay = self._layouts.get(msgid)
        if lay is None:
            lay = self._layouts[msgid] = _layout_of(self.classes[msgid])
        return lay


@functools.lru_cache(maxsize=None)
def dialect(name: str = "ardupilotmega") -> Dialect:
    """The :class:`Dialect` of that name, built once per process."""
    return Dialect(name)


# -- byte blocks ------------------------------------------------------------------------------------------------------
def _blocks(buf: np.ndarray, width: int, dtype=None) -> np.ndarray:
    """Every ``width``-byte window of ``buf`` as one element of ``dtype`` (default raw bytes), one byte apart.

    Indexing this view with record positions copies each block whole, which is several times faster than gathering
    the same bytes one at a time and needs no per-byte index arrays. It reads the file in place (read-only).
    """
    dt = np.dtype((np.void, width)) if dtype is None else np.dtype(dtype)
    count = buf.shape[0] - dt.itemsize + 1
    if count <= 0:
        return np.zeros(0, dt)
    return np.ndarray(shape=(count,), dtype=dt, buffer=buf, strides=(1,))


# -- frame fields -----------------------------------------------------------------------------------------------------
@dataclass
class _Frames:
    """Header fields of the frames at record starts ``pos`` (each frame begins at ``pos + 8`` with a marker).

    Lengths are int16 (a frame is at most 280 bytes): these arrays are as long as the file has frames, and halving
    their width is most of what the per-frame passes cost.
    """

    pos: np.ndarray  # int64 record starts
    v2: np.ndarray  # bool
    plen: np.ndarray  # int16 payload length as sent
    flags: np.ndarray  # uint8 incompat flags (0 for v1)
    flen: np.ndarray  # int16 whole frame length, marker to CRC (and signature)
    fits: np.ndarray  # bool: the frame ends inside the file

    def take(self, idx) -> "_Frames":
        return _Frames(self.pos[idx], self.v2[idx], self.plen[idx], self.flags[idx], self.flen[idx], self.fits[idx])

    @property
    def any_v2(self) -> bool:
        return bool(self.v2.any())


def _frame_shapes(buf: np.ndarray, pos: np.ndarray) -> _Frames:
    """Lengths of the frames at record starts ``pos``, all of which have a marker at ``pos + 8``."""
    n = buf.shape[0]
    f = pos + TIME_BYTES
    v2 = buf[f] == MARKER_V2
    # mode="clip": a marker in the last bytes of the file has no length byte; its frame will not fit anyway.
    plen = buf.take(f + 1, mode="clip").astype(np.int16)
    if v2.any():
        flags = np.where(v2, buf.take(f + 2, mode="clip"), np.uint8(0))
        flen = plen + np.where(v2, np.int16(HEADER_V2 + CRC_BYTES), np.int16(HEADER_V1 + CRC_BYTES))
        flen += np.where(flags & IFLAG_SIGNED, np.int16(SIGNATURE_BYTES), np.int16(0))
    else:  # MAVLink 1 only: the common case of older logs, without the per-frame selects
        flags = np.zeros(pos.size, np.uint8)
        flen = plen + np.int16(HEADER_V1 + CRC_BYTES)
    return _Frames(pos, v2, plen, flags, flen, f + flen <= n)


def _msgids(buf: np.ndarray, fr: _Frames) -> np.ndarray:
    """Message ids (int64) of frames that fit."""
    f = fr.pos + TIME_BYTES
    v1id = buf[f + 5].astype(np.int64)
    if not fr.any_v2:
        return v1id
    # compid and the three id bytes as one little-endian uint32 (fancy indexing: take() would copy the whole view).
    v2id = _blocks(buf, 4, "<u4")[np.minimum(f + 6, buf.shape[0] - 4)].astype(np.int64) >> 8
    return np.where(fr.v2, v2id, v1id)


def _marker_restart(marker: int) -> int:
    """The CRC register value that becomes the initial 0xFFFF once ``marker`` is fed through it (see _crc_good)."""
    s = np.arange(1 << 16, dtype=np.uint32)
    after = (s >> 8) ^ _T8[(s ^ marker) & 0xFF]
    hits = np.flatnonzero(after == 0xFFFF)
    assert hits.size == 1  # one byte step is a bijection of the register
    return int(hits[0])


_RESTART = np.zeros(256, np.uint16)
_RESTART[MARKER_V1] = _marker_restart(MARKER_V1)
_RESTART[MARKER_V2] = _marker_restart(MARKER_V2)


def _crc_good(buf: np.ndarray, fr: _Frames, seed: np.ndarray) -> np.ndarray:
    """Whether each frame's stored CRC matches (all frames must fit; ``seed`` is each frame's crc_extra byte).

    Each frame's CRC input (the bytes after the marker up to the CRC) and the stored CRC are copied out as one block
    of 16-bit words, and all frames with the same block width go through the table together, one word position per
    numpy step. When the input has an odd length the block starts one byte early, at the marker, so that it still
    divides into words; the register then starts from the value that feeding the marker turns into 0xFFFF, which
    leaves the result unchanged. Frames are taken in file-order segments so that the copies of one segment come from
    a few MB of the file that stay in cache.
    """
    ok = np.zeros(fr.pos.size, dtype=bool)
    if fr.pos.size == 0:
        return ok
    dlen = fr.flen - np.int16(CRC_BYTES + 1)
    if fr.any_v2:
        dlen -= np.where(fr.flags & IFLAG_SIGNED, np.int16(SIGNATURE_BYTES), np.int16(0))
        restart = np.where(fr.v2, _RESTART[MARKER_V2], _RESTART[MARKER_V1])
    else:
        restart = _RESTART[MARKER_V1]
    odd = (dlen & 1).astype(bool)
    first = fr.pos + (TIME_BYTES + 1) - odd  # where each block starts
    width = dlen + odd + np.int16(CRC_BYTES)  # even; int16 keys sort by radix
    init = np.where(odd, restart, np.uint16(0xFFFF)).astype(np.uint16)
    views: dict[int, np.ndarray] = {}
    tmp = np.empty(min(_CRC_SEGMENT, fr.pos.size), np.uint16)
    for lo in range(0, fr.pos.size, _CRC_SEGMENT):
        seg = slice(lo, lo + _CRC_SEGMENT)
        w_seg, first_seg, init_seg, seed_seg = width[seg], first[seg], init[seg], seed[seg]
        ok_seg = np.zeros(w_seg.size, dtype=bool)
        order = np.argsort(w_seg, kind="stable")
        cuts = np.flatnonzero(np.diff(w_seg[order])) + 1
        for grp in np.split(order, cuts):
            w = int(w_seg[grp[0]])
            view = views.get(w)
            if view is None:
                view = views[w] = _blocks(buf, w)
            words = view[first_seg[grp]].view("<u2").reshape(grp.size, w // 2)
            crc = init_seg[grp]
            t = tmp[:grp.size]
            for k in range(w // 2 - 1):
                np.bitwise_xor(crc, words[:, k], out=t)
                np.take(_T16, t, out=crc)
            crc = (crc >> 8) ^ _T8[(crc ^ seed_seg[grp]) & 0xFF]
            ok_seg[grp] = crc == words[:, -1]
        ok[seg] = ok_seg
    return ok


def _validate(buf: np.ndarray, dia: Dialect, fr: _Frames) -> tuple[np.ndarray, np.ndarray]:
    """For frames ``fr``: (valid, msgid). Valid = fits, known id, no incompat flag but "signed", good CRC."""
    if fr.fits.all():  # always so for the frames of a walk
        fit, sub = None, fr
    else:
        fit = np.flatnonzero(fr.fits)
        sub = fr.take(fit)
    ids = _msgids(buf, sub)
    extra = dia.crc_extra[np.minimum(ids, dia.max_id + 1)]  # the table's last slot is -1 (unknown)
    usable = extra >= 0
    if sub.any_v2:
        usable &= (sub.flags & ~np.uint8(IFLAG_SIGNED)) == 0
    if usable.all():
        good = _crc_good(buf, sub, extra.astype(np.uint16))
    else:
        check = np.flatnonzero(usable)
        good = np.zeros(sub.pos.size, dtype=bool)
        good[check] = _crc_good(buf, sub.take(check), extra[check].astype(np.uint16))
    if fit is None:
        return good, ids
    valid = np.zeros(fr.pos.size, dtype=bool)
    msgid = np.full(fr.pos.size, -1, dtype=np.int64)
    valid[fit] = good
    msgid[fit] = ids
    return valid, msgid


def _is_marker(b: np.ndarray) -> np.ndarray:
    # FD and FE are the only bytes with (b - 0xFD) mod 256 < 2: two passes instead of three.
    return (b - np.uint8(MARKER_V2)) < 2


def _marker_positions(buf: np.ndarray) -> np.ndarray:
    """Record starts ``p`` with a frame marker at ``p + 8`` (int64, in order), scanned in cache-sized blocks."""
    n = buf.shape[0]
    out = []
    tmp = np.empty(_SCAN_BLOCK, np.uint8)
    hit = np.empty(_SCAN_BLOCK, bool)
    for lo in range(TIME_BYTES, n, _SCAN_BLOCK):
        blk = buf[lo:lo + _SCAN_BLOCK]
        m = blk.shape[0]
        np.subtract(blk, np.uint8(MARKER_V2), out=tmp[:m])
        np.less(tmp[:m], 2, out=hit[:m])
        h = np.flatnonzero(hit[:m])
        if h.size:
            h += lo - TIME_BYTES
            out.append(h)
    return np.concatenate(out).astype(np.int64, copy=False) if out else np.zeros(0, np.int64)


@dataclass
class _Walk:
    records: np.ndarray  # int64 indexes into the candidates of every in-sync record consumed, in file order
    truncated: int  # in-sync frames cut by the end of the file
    cut_bytes: int  # bytes from the start of such a frame's record to the end of the file


class _Walker:
    """Follows the record chain from the start of the file (see the module docstring for the rules)."""

    def __init__(self, buf: np.ndarray, dia: Dialect):
        self.buf = buf
        self.n = buf.shape[0]
        self.dia = dia
        self.cand = _marker_positions(buf)  # every possible record start
        self.shapes = _frame_shapes(buf, self.cand)
        self.nxt = self.cand + TIME_BYTES + self.shapes.flen  # where the next record starts if this one is real

    def likely(self) -> np.ndarray:
        """Indexes of the candidates that look like real records: their timestamp's top 16 bits are common among
        all candidates, and their frame ends at the end of the file or at another candidate."""
        buf, cand, nxt, n = self.buf, self.cand, self.nxt, self.n
        if cand.size == 0:
            return np.zeros(0, np.int64)
        # The two top bytes read as one little-endian word: a byte-swapped prefix is as good a key and costs no swap.
        prefix = _blocks(buf, 2, "<u2")[cand].astype(np.intp)
        hist = np.bincount(prefix, minlength=1 << 16)
        popular = hist >= max(2, int(_POPULAR_PREFIX_SHARE * cand.size))
        # Near the end of the file the clipped read may call a frame chained that is not: that only costs speed.
        chained = _is_marker(buf.take(nxt + TIME_BYTES, mode="clip")) | (nxt == n)
        return np.flatnonzero(popular[prefix] & chained)

    def resync(self, q: int) -> int | None:
        """Index of the first candidate at or after position ``q`` that holds a complete frame with a known id and a
        good CRC, or None. Checked in growing batches: a short gap costs little, a long stretch of junk is still
        scanned vectorised."""
        i = int(np.searchsorted(self.cand, q))
        k = 32
        while i < self.cand.size:
            sl = slice(i, min(i + k, self.cand.size))
            valid, _ = _validate(self.buf, self.dia, self.shapes.take(sl))
            hit = np.flatnonzero(valid)
            if hit.size:
                return i + int(hit[0])
            i = sl.stop
            k = min(k * 4, 1 << 16)
        return None

    def walk(self) -> _Walk:
        cand, n = self.cand, self.n
        kidx = self.likely()
        kept = cand[kidx]
        knxt = self.nxt[kidx]
        fits = self.shapes.fits
        # Kept indexes where the chain does not simply step to the next kept candidate (always includes the last).
        irregular = np.flatnonzero(np.append(knxt[:-1] != kept[1:], True)) if kidx.size else np.zeros(0, np.int64)
        pieces: list[np.ndarray] = []
        truncated = cut_bytes = 0
        pos = 0  # in sync at the start of the file
        ci: int | None
        while pos < n:
            i = int(np.searchsorted(kept, pos))
            if i < kept.size and int(kept[i]) == pos:
                # Fast path: a run of kept candidates that chain one to the next.
                j = int(irregular[np.searchsorted(irregular, i)])
                if fits[kidx[j]]:
                    pieces.append(kidx[i:j + 1])
                    pos = int(knxt[j])
                    continue
                if j > i:
                    pieces.append(kidx[i:j])
                truncated += 1
                cut_bytes += n - int(kept[j])
                ci = self.resync(int(kept[j]) + 1)
            else:
                # Slow path: one step in Python.
                ci = int(np.searchsorted(cand, pos))
                if ci < cand.size and int(cand[ci]) == pos:
                    if fits[ci]:
                        pieces.append(np.array([ci], np.int64))
                        pos = int(self.nxt[ci])
                        continue
                    truncated += 1
                    cut_bytes += n - pos
                ci = self.resync(pos + 1)
            if ci is None:
                break
            pos = int(cand[ci])
        records = np.concatenate(pieces) if pieces else np.zeros(0, np.int64)
        return _Walk(records, truncated, cut_bytes)


def _walk_vectorised(buf: np.ndarray, dia: Dialect) -> tuple[_Frames, np.ndarray, np.ndarray, _Walk]:
    """Walk and check a whole file: (frames stepped over, valid, msgid, the walk's totals)."""
    walker = _Walker(buf, dia)
    walk = walker.walk()
    fr = walker.shapes.take(walk.records)
    valid, msgid = _validate(buf, dia, fr)
    return fr, valid, msgid, walk


def _walk_sequential(buf, dia: Dialect) -> tuple[list[int], list[bool], int]:
    """The same walk in plain Python, one record or one byte at a time: (record starts, valid, frames cut).

    Written for clarity, not speed: it is the statement of the rules that the vectorised walk is tested against.
    """
    data = bytes(buf)
    n = len(data)

    def frame_length(p: int) -> int | None:
        """Length of the frame in the record at ``p``; None when byte ``p + 8`` is not a marker."""
        f = p + TIME_BYTES
        if f >= n or data[f] not in (MARKER_V1, MARKER_V2):
            return None
        if f + 1 >= n:
            return n  # no length byte: cannot fit
        if data[f] == MARKER_V1:
            return HEADER_V1 + data[f + 1] + CRC_BYTES
        signed = f + 2 < n and data[f + 2] & IFLAG_SIGNED
        return HEADER_V2 + data[f + 1] + CRC_BYTES + (SIGNATURE_BYTES if signed else 0)

    def frame_valid(p: int) -> bool:
        f = p + TIME_BYTES
        if data[f] == MARKER_V2:
            if data[f + 2] & ~IFLAG_SIGNED:
                return False
            hdr, msgid = HEADER_V2, data[f + 7] | data[f + 8] << 8 | data[f + 9] << 16
        else:
            hdr, msgid = HEADER_V1, data[f + 5]
        cls = dia.classes.get(msgid)
        if cls is None:
            return False
        end = f + hdr + data[f + 1]
        crc = crc16_mcrf4xx(bytes([cls.crc_extra]), crc16_mcrf4xx(data[f + 1:end]))
        return crc == data[end] | data[end + 1] << 8

    records: list[int] = []
    valid: list[bool] = []
    truncated = 0
    pos, in_sync = 0, True
    while pos < n:
        length = frame_length(pos)
        fits = length is not None and pos + TIME_BYTES + length <= n
        if in_sync:
            if fits:
                records.append(pos)
                valid.append(frame_valid(pos))
                pos += TIME_BYTES + length
                continue
            truncated += length is not None
            in_sync = False
            pos += 1
        elif fits and frame_valid(pos):
            in_sync = True
        else:
            pos += 1
    return records, valid, truncated


# -- decoding ---------------------------------------------------------------------------------------------------------
def _decode_chars(col: np.ndarray) -> np.ndarray:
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
        fr, valid, msgid, walk = _walk_vectorised(buf, self._dia)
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
        fr = _frame_shapes(buf, pos)
        f = pos + TIME_BYTES
        sysid = buf[f + np.where(fr.v2, 5, 3)]
        compid = buf[f + np.where(fr.v2, 6, 4)]
        ts = _blocks(buf, TIME_BYTES, ">u8")[pos].astype(np.int64)

        # Payloads as records of the full layout. MAVLink 2 senders drop trailing zero bytes and MAVLink 1 frames
        # carry no extension fields, so a short payload is copied into a zeroed record; a longer one is cut to the
        # known fields (both as pymavlink does).
        full = lay.payload_length
        start = f + np.where(fr.v2, HEADER_V2, HEADER_V1)
        complete = fr.plen >= full
        if complete.all():
            rec = _blocks(buf, full, lay.dtype)[start]
        else:
            rec = np.zeros(pos.size, lay.dtype)
            rec[complete] = _blocks(buf, full, lay.dtype)[start[complete]]
            raw = rec.view(np.uint8).reshape(pos.size, full)
            short = np.flatnonzero(~complete)
            for length in np.unique(fr.plen[short]).tolist():
                if length:
                    sel = short[fr.plen[short] == length]
                    raw[sel, :length] = _blocks(buf, length)[start[sel]].view(np.uint8).reshape(sel.size, length)
        cols: dict[str, np.ndarray] = {}
        for name in lay.fieldnames:
            v = rec[name]
            if name in lay.char_fields:
                cols[name] = _decode_chars(v)
            else:
                cols[name] = np.ascontiguousarray(v.astype(v.dtype.newbyteorder("="), copy=False))
        return TlogTable(lay.name, lay.msgid, ts, sysid, compid, cols)


def open_tlog(path: str | os.PathLike, dialect: str = "ardupilotmega") -> TlogLog:
    """Open and walk a tlog; raises :class:`LogError` for anything that is not one."""
    return TlogLog(path, dialect).open()
