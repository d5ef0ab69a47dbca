"""The frame scanner of MAVLink telemetry logs (``.tlog``): where the records are and which frames are good, by
the walk and the CRC, vectorised with numpy. Bytes only; decoding the frames is :mod:`logtools.readers.tlog`.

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
the very next kept candidate: at false candidates inside payloads, at damage, and at records the filter missed. The
filter only decides what is fast; every step of the chain is still taken from the bytes themselves, and
:func:`walk_sequential` states the same rules one byte at a time for the tests to hold the fast walk to.

CRC checking works on groups of frames at once. The CRC (CRC-16/MCRF4XX, also called X.25: over the frame after its
marker, then the message's ``crc_extra`` byte, :mod:`logtools.readers.mavlink_dialect`) runs over all frames of one
length together, two bytes per numpy step through a 65536-entry table.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from logtools.readers.mavlink_dialect import Dialect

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


# -- byte blocks ------------------------------------------------------------------------------------------------------
def blocks(buf: np.ndarray, width: int, dtype=None) -> np.ndarray:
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
class Frames:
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

    def take(self, idx) -> "Frames":
        return Frames(self.pos[idx], self.v2[idx], self.plen[idx], self.flags[idx], self.flen[idx], self.fits[idx])

    @property
    def any_v2(self) -> bool:
        return bool(self.v2.any())


def frame_shapes(buf: np.ndarray, pos: np.ndarray) -> Frames:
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
    return Frames(pos, v2, plen, flags, flen, f + flen <= n)


def _msgids(buf: np.ndarray, fr: Frames) -> np.ndarray:
    """Message ids (int64) of frames that fit."""
    f = fr.pos + TIME_BYTES
    v1id = buf[f + 5].astype(np.int64)
    if not fr.any_v2:
        return v1id
    # compid and the three id bytes as one little-endian uint32 (fancy indexing: take() would copy the whole view).
    v2id = blocks(buf, 4, "<u4")[np.minimum(f + 6, buf.shape[0] - 4)].astype(np.int64) >> 8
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


def _crc_good(buf: np.ndarray, fr: Frames, seed: np.ndarray) -> np.ndarray:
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
                view = views[w] = blocks(buf, w)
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


def validate_frames(buf: np.ndarray, dia: Dialect, fr: Frames) -> tuple[np.ndarray, np.ndarray]:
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
class Walk:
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
        self.shapes = frame_shapes(buf, self.cand)
        self.nxt = self.cand + TIME_BYTES + self.shapes.flen  # where the next record starts if this one is real

    def likely(self) -> np.ndarray:
        """Indexes of the candidates that look like real records: their timestamp's top 16 bits are common among
        all candidates, and their frame ends at the end of the file or at another candidate."""
        buf, cand, nxt, n = self.buf, self.cand, self.nxt, self.n
        if cand.size == 0:
            return np.zeros(0, np.int64)
        # The two top bytes read as one little-endian word: a byte-swapped prefix is as good a key and costs no swap.
        prefix = blocks(buf, 2, "<u2")[cand].astype(np.intp)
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
            valid, _ = validate_frames(self.buf, self.dia, self.shapes.take(sl))
            hit = np.flatnonzero(valid)
            if hit.size:
                return i + int(hit[0])
            i = sl.stop
            k = min(k * 4, 1 << 16)
        return None

    def walk(self) -> Walk:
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
        return Walk(records, truncated, cut_bytes)


def walk_vectorised(buf: np.ndarray, dia: Dialect) -> tuple[Frames, np.ndarray, np.ndarray, Walk]:
    """Walk and check a whole file: (frames stepped over, valid, msgid, the walk's totals)."""
    walker = _Walker(buf, dia)
    walk = walker.walk()
    fr = walker.shapes.take(walk.records)
    valid, msgid = validate_frames(buf, dia, fr)
    return fr, valid, msgid, walk


def walk_sequential(buf, dia: Dialect) -> tuple[list[int], list[bool], int]:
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
