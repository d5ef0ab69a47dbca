"""ArduPilot DataFlash (``.bin``) log writer, producing logs laid out as ArduCopter 4.6 writes them.

The simulated vehicle logs hours of 10-50 Hz data, and the log-ingest tests need hybrid-drone logs that no public
log provides, so the writer is built around bulk, vectorised encoding: a block of records of one type is one numpy
structured array, turned into bytes in one go.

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

Value convention
----------------
The writer takes **the numbers pymavlink's reader gives back**, so writing what was read is a round trip:

* ``c C e E`` (int16/uint16/int32/uint32 "× 100"): pass the physical value; the stored integer is
  ``round(value * 100)``. E.g. XKF1.Roll is ``c``: pass 12.34 (deg), the log holds 1234.
* ``L`` (int32 latitude/longitude): pass degrees; the stored integer is ``round(value * 1e7)``.
* plain integers (``b B M h H i I q Q``, and ``a`` = int16[32]): pass integers; floats are rounded to the nearest
  integer (never truncated), NaN is refused.
* ``f d g``: stored as float32 / float64 / float16. NaN and ±inf are kept (ArduPilot logs NaN for "not available").
* ``n N Z`` (char[4]/[16]/[64]): pass ``str`` (ASCII) or ``bytes``; stored NUL padded, without a terminator when
  the text fills the field.

pymavlink divides ``c C e E`` by 100 and ``L`` by 1e7 when reading, so the values read back equal the values written
up to the format's resolution (0.01 or 1e-7) and exactly when the value was already on that grid. The FMTU
multipliers are metadata only; the writer never applies them (applying both would scale twice).
Note that pymavlink reads the flight-mode ``M`` as a *signed* byte, so mode numbers above 127 come back negative.

Rounding uses round-half-to-even both in :meth:`DataFlashWriter.write` and in the vectorised paths, so one record
written either way gives identical bytes.

Errors
------
An unknown message name, the wrong number of values, a missing or unknown column, text that is not ASCII or longer
than its field, NaN in an integer field, or a value that does not fit its stored type raises :class:`ValueError`
naming the message and field. Validation happens before anything is written, so a failed call writes nothing.

Importing this module imports numpy and the standard library only.
"""

from __future__ import annotations

import math
import os
import secrets
import struct
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from sitl.logformats import FORMAT_SIZES, HEADER_LEN, LAYOUTS, MULTS, UNITS, Layout

__all__ = ["DataFlashWriter", "RecordBuffer"]

HEAD1 = 0xA3
HEAD2 = 0x95
FMT_ID = 128
_META_NAMES = ("FMT", "FMTU", "UNIT", "MULT")
_MIN_FMTU_TIME_US = 256  # see DataFlashWriter._fmtu_bytes
_BLOCK_RECORDS = 1 << 16  # records merged per step, which bounds the padded block to a few MB


@dataclass(frozen=True)
class _CharSpec:
    """How one format character is stored: kind, numpy dtype, struct code, scale and integer range."""

    kind: str  # "int", "float", "str" or "array" (int16[32])
    dtype: object
    code: str
    type_name: str
    scale: float = 1.0
    lo: int = 0
    hi: int = 0
    size: int = 0  # bytes, for strings


def _int(dtype: str, code: str, bits: int, signed: bool, scale: float = 1.0) -> _CharSpec:
    lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if signed else (0, (1 << bits) - 1)
    return _CharSpec("int", dtype, code, f"{'' if signed else 'u'}int{bits}", scale, lo, hi)


_CHARS: dict[str, _CharSpec] = {
    "b": _int("i1", "b", 8, True), "B": _int("u1", "B", 8, False),
    # ArduPilot stores the flight mode as uint8 (pymavlink reads it back signed).
    "M": _int("u1", "B", 8, False),
    "h": _int("<i2", "h", 16, True), "H": _int("<u2", "H", 16, False),
    "i": _int("<i4", "i", 32, True), "I": _int("<u4", "I", 32, False),
    "q": _int("<i8", "q", 64, True), "Q": _int("<u8", "Q", 64, False),
    "c": _int("<i2", "h", 16, True, 100.0), "C": _int("<u2", "H", 16, False, 100.0),
    "e": _int("<i4", "i", 32, True, 100.0), "E": _int("<u4", "I", 32, False, 100.0),
    "L": _int("<i4", "i", 32, True, 1.0e7),
    "f": _CharSpec("float", "<f4", "f", "float32"), "d": _CharSpec("float", "<f8", "d", "float64"),
    "g": _CharSpec("float", "<f2", "e", "float16"),
    "n": _CharSpec("str", "S4", "4s", "char[4]", size=4), "N": _CharSpec("str", "S16", "16s", "char[16]", size=16),
    "Z": _CharSpec("str", "S64", "64s", "char[64]", size=64),
    "a": _CharSpec("array", ("<i2", (32,)), "32h", "int16[32]", 1.0, -(1 << 15), (1 << 15) - 1),
}
assert all(np.dtype(s.dtype if not isinstance(s.dtype, tuple) else [("x",) + s.dtype]).itemsize == FORMAT_SIZES[c]
           for c, s in _CHARS.items())


def _describe(spec: _CharSpec, ch: str) -> str:
    """Human description of a stored integer type, for error messages."""
    if spec.scale != 1.0:
        return (f"{spec.type_name} ('{ch}' stores round(value*{spec.scale:g}), so "
                f"{spec.lo / spec.scale:.10g}..{spec.hi / spec.scale:.10g})")
    return f"{spec.type_name} ({ch!r}, {spec.lo}..{spec.hi})"


class _Codec:
    """Everything needed to encode one layout with one message id."""

    def __init__(self, layout: Layout, type_id: int):
        self.layout = layout
        self.name = layout.name
        self.type_id = type_id
        self.length = layout.length
        self.specs = [_CHARS[ch] for ch in layout.format]
        fields = [("_hdr", "u1", (3,))]
        for i, spec in enumerate(self.specs):
            if isinstance(spec.dtype, tuple):
                fields.append((f"f{i}", spec.dtype[0], spec.dtype[1]))
            else:
                fields.append((f"f{i}", spec.dtype))
        self.dtype = np.dtype(fields)
        assert self.dtype.itemsize == self.length
        self.struct = struct.Struct("<BBB" + "".join(s.code for s in self.specs))
        self.header = np.array([HEAD1, HEAD2, type_id], np.uint8)
        self.timed = layout.format[0] == "Q" and layout.columns[0] == "TimeUS"

    def where(self, i: int) -> str:
        return f"{self.name}.{self.layout.columns[i]}"


# ---------------------------------------------------------------------------------------------------------------
# single values
# ---------------------------------------------------------------------------------------------------------------
def _scalar_int(codec: _Codec, i: int, v) -> int:
    spec = codec.specs[i]
    ch = codec.layout.format[i]
    if isinstance(v, (bool, np.bool_)):
        v = int(v)
    if isinstance(v, (str, bytes)):
        raise ValueError(f"{codec.where(i)}: expected a number, got {v!r}")
    if isinstance(v, (int, np.integer)) and spec.scale == 1.0:
        iv = int(v)
    else:
        try:
            fv = float(v)
        except (TypeError, ValueError):
            raise ValueError(f"{codec.where(i)}: expected a number, got {v!r}") from None
        if not math.isfinite(fv * spec.scale):
            raise ValueError(f"{codec.where(i)}: {v!r} cannot be stored in integer field {_describe(spec, ch)}")
        iv = round(fv * spec.scale)
    if not spec.lo <= iv <= spec.hi:
        raise ValueError(f"{codec.where(i)}: value {v!r} does not fit {_describe(spec, ch)}")
    return iv


def _scalar_text(codec: _Codec, i: int, v, truncate: bool = False) -> bytes:
    size = codec.specs[i].size
    if isinstance(v, str):
        try:
            b = v.encode("ascii")
        except UnicodeEncodeError:
            raise ValueError(f"{codec.where(i)}: text must be ASCII, got {v!r}") from None
    elif isinstance(v, (bytes, bytearray, np.bytes_)):
        b = bytes(v)
    else:
        raise ValueError(f"{codec.where(i)}: expected text, got {v!r}")
    if len(b) > size:
        if truncate:
            return b[:size]
        raise ValueError(f"{codec.where(i)}: {v!r} is {len(b)} bytes; the field holds {size}")
    return b


def _pack_record(codec: _Codec, values: tuple, truncate_text: bool = False) -> bytes:
    """One record's bytes (header included) from Python values; see the module docstring for the convention."""
    lay = codec.layout
    if len(values) != len(codec.specs):
        raise ValueError(f"{lay.name} takes {len(codec.specs)} values ({lay.columns_text}), got {len(values)}")
    out: list = [HEAD1, HEAD2, codec.type_id]
    for i, (spec, v) in enumerate(zip(codec.specs, values)):
        if spec.kind == "int":
            out.append(_scalar_int(codec, i, v))
        elif spec.kind == "float":
            if isinstance(v, (str, bytes)):
                raise ValueError(f"{codec.where(i)}: expected a number, got {v!r}")
            try:
                out.append(float(v))
            except (TypeError, ValueError):
                raise ValueError(f"{codec.where(i)}: expected a number, got {v!r}") from None
        elif spec.kind == "str":
            out.append(_scalar_text(codec, i, v, truncate_text))
        else:
            arr = np.asarray(v)
            if arr.shape != (32,):
                raise ValueError(f"{codec.where(i)}: expected 32 int16 values, got shape {arr.shape}")
            out.extend(int(x) for x in _column_int(codec, i, arr))
    try:
        return codec.struct.pack(*out)
    except OverflowError:
        # Only a float beyond its format's range gets here; find which one for the message.
        for i, (spec, v) in enumerate(zip(codec.specs, values)):
            if spec.kind == "float":
                try:
                    struct.pack("<" + spec.code, float(v))
                except OverflowError:
                    raise ValueError(f"{codec.where(i)}: value {v!r} is out of range for "
                                     f"{spec.type_name}") from None
        raise


# ---------------------------------------------------------------------------------------------------------------
# columns
# ---------------------------------------------------------------------------------------------------------------
def _numeric(codec: _Codec, i: int, arr: np.ndarray) -> np.ndarray:
    """``arr`` as a numeric array, or a ValueError naming the field."""
    if arr.dtype == object:
        try:
            arr = np.asarray(arr.tolist())
        except (TypeError, ValueError):
            pass
    if arr.dtype.kind == "b":
        arr = arr.astype(np.int64)
    if arr.dtype.kind not in "iuf":
        raise ValueError(f"{codec.where(i)}: expected numbers, got an array of {arr.dtype}")
    return arr


def _bad_value(codec: _Codec, i: int, arr: np.ndarray, ok: np.ndarray, what: str) -> ValueError:
    """The error for the first element of ``arr`` where ``ok`` is False."""
    k = int(np.flatnonzero(~ok.reshape(-1))[0])
    row = ""
    if arr.ndim:
        row = f" (row {k // (arr.size // arr.shape[0]) if arr.shape[0] else k})"
    return ValueError(f"{codec.where(i)}: value {arr.reshape(-1)[k].item()!r}{row} {what}")


def _column_int(codec: _Codec, i: int, arr: np.ndarray) -> np.ndarray:
    spec = codec.specs[i]
    ch = codec.layout.format[i]
    arr = _numeric(codec, i, arr)
    if arr.size == 0:
        return arr
    if arr.dtype.kind in "iu" and spec.scale == 1.0:
        # Exact integer path: an input type that cannot leave the range needs no look at the data; otherwise
        # min/max are compared as Python ints, so 64-bit bounds are exact.
        info = np.iinfo(arr.dtype)
        if (info.min >= spec.lo and info.max <= spec.hi) or \
                (int(arr.min()) >= spec.lo and int(arr.max()) <= spec.hi):
            return arr
        raise _bad_value(codec, i, arr, (arr >= spec.lo) & (arr <= spec.hi), f"does not fit {_describe(spec, ch)}")
    with np.errstate(over="ignore", invalid="ignore"):
        v = np.rint(arr.astype(np.float64) * spec.scale)
    # lo and hi + 1 are 0 or powers of two, so these float comparisons are exact even for 64-bit types.
    lo, hi1 = float(spec.lo), float(spec.hi + 1)
    if np.isfinite(v).all() and v.min() >= lo and v.max() < hi1:
        return v
    raise _bad_value(codec, i, arr, np.isfinite(v) & (v >= lo) & (v < hi1), f"does not fit {_describe(spec, ch)}")


def _column_float(codec: _Codec, i: int, arr: np.ndarray) -> np.ndarray:
    spec = codec.specs[i]
    arr = _numeric(codec, i, arr)
    if arr.dtype == spec.dtype:
        return arr
    with np.errstate(over="ignore", invalid="ignore"):
        out = arr.astype(spec.dtype)
    # Only a narrowing cast can overflow; an infinity that was finite before is an out-of-range value.
    if out.dtype.itemsize < arr.dtype.itemsize and arr.size and np.isinf(out).any():
        ok = ~(np.isinf(out) & np.isfinite(arr))
        if not ok.all():
            raise _bad_value(codec, i, arr, ok, f"is out of range for {spec.type_name}")
    return out


def _column_text(codec: _Codec, i: int, arr: np.ndarray) -> np.ndarray:
    size = codec.specs[i].size
    if arr.dtype == object:
        items = arr.reshape(-1).tolist()
        if all(isinstance(x, (bytes, bytearray, np.bytes_)) for x in items):
            arr = np.asarray([bytes(x) for x in items], dtype="S").reshape(arr.shape)
        elif all(isinstance(x, str) for x in items):
            arr = np.asarray(items, dtype="U").reshape(arr.shape)
    if arr.dtype.kind == "U":
        try:
            arr = np.char.encode(arr, "ascii")
        except UnicodeEncodeError:
            flat = arr.reshape(-1)
            k = next(j for j, s in enumerate(flat.tolist()) if not s.isascii())
            raise ValueError(f"{codec.where(i)}: text must be ASCII, got {flat[k]!r} (row {k})") from None
    elif arr.dtype.kind != "S":
        raise ValueError(f"{codec.where(i)}: expected text, got an array of {arr.dtype}")
    if arr.dtype.itemsize > size:
        lengths = np.char.str_len(arr).reshape(-1)
        k = int(np.flatnonzero(lengths > size)[0])
        raise ValueError(f"{codec.where(i)}: {arr.reshape(-1)[k]!r} (row {k}) is {int(lengths[k])} bytes; "
                         f"the field holds {size}")
    return arr


def _encode_columns(codec: _Codec, columns: Mapping[str, object]) -> np.ndarray:
    """Records of one type as a ``(n, length)`` uint8 matrix (headers included), rows in the given order."""
    lay = codec.layout
    if not isinstance(columns, Mapping):
        raise ValueError(f"{lay.name}: columns must be a mapping of column name to values")
    missing = [c for c in lay.columns if c not in columns]
    unknown = [c for c in columns if c not in lay.columns]
    if missing or unknown:
        parts = []
        if missing:
            parts.append(f"missing {', '.join(missing)}")
        if unknown:
            parts.append(f"unknown {', '.join(map(str, unknown))}")
        raise ValueError(f"{lay.name}: {'; '.join(parts)} (the layout has {lay.columns_text})")
    arrays = []
    n = None
    for i, col in enumerate(lay.columns):
        arr = np.asarray(columns[col])
        row_ndim = 1 if codec.specs[i].kind == "array" else 0
        if arr.ndim == row_ndim + 1:
            if n is None:
                n = arr.shape[0]
            elif arr.shape[0] != n:
                raise ValueError(f"{codec.where(i)}: {arr.shape[0]} rows where earlier columns have {n}")
        elif arr.ndim != row_ndim:
            raise ValueError(f"{codec.where(i)}: expected a 1-D column (or a scalar), got shape {arr.shape}")
        if row_ndim and arr.shape[-1] != 32:
            raise ValueError(f"{codec.where(i)}: 'a' fields hold 32 int16 values, got {arr.shape[-1]}")
        arrays.append(arr)
    n = 1 if n is None else n
    rec = np.empty(n, codec.dtype)
    if n == 0:
        return rec.view(np.uint8).reshape(0, codec.length)
    converted = []
    for i, (spec, arr) in enumerate(zip(codec.specs, arrays)):
        if spec.kind in ("int", "array"):
            converted.append(_column_int(codec, i, arr))
        elif spec.kind == "float":
            converted.append(_column_float(codec, i, arr))
        else:
            converted.append(_column_text(codec, i, arr))
    rec["_hdr"] = codec.header
    for i, v in enumerate(converted):
        rec[f"f{i}"] = v  # broadcasts scalars; casts the already range-checked values
    return rec.view(np.uint8).reshape(n, codec.length)


def _times(codec: _Codec, mat: np.ndarray) -> np.ndarray:
    """TimeUS of each encoded record (the uint64 right after the header)."""
    return np.ascontiguousarray(mat[:, HEADER_LEN:HEADER_LEN + 8]).view("<u8").reshape(-1)


# ---------------------------------------------------------------------------------------------------------------
# the writer
# ---------------------------------------------------------------------------------------------------------------
class DataFlashWriter:
    """Write an ArduPilot DataFlash log. Nothing touches the disk until :meth:`open`.

    The log is written to a hidden temporary file beside ``path`` and renamed to ``path`` by :meth:`close`, so
    ``path`` either does not exist or holds a complete log; :meth:`abort` removes the temporary file. As a context
    manager the writer opens on entry, closes on a normal exit and aborts when the block raises.

    Parameters
    ----------
    path : str or os.PathLike
        Final location of the log.
    layouts : mapping of str to Layout
        Message types the writer knows, by name (default: :data:`sitl.logformats.LAYOUTS`). FMT, FMTU, UNIT and MULT
        are always the built-in ones; a table that redefines them is refused.
    static_ids : bool
        Use each layout's recorded 4.6.2 ``type_id`` when it is free (default). False numbers every type
        dynamically, which gives logs whose ids differ from 4.6.2's, for testing that readers never rely on ids.
    buffer_bytes : int
        Size of the file buffer.

    Examples
    --------
    >>> with DataFlashWriter("flight.bin") as log:                       # doctest: +SKIP
    ...     log.param("BATT2_MONITOR", 17, default=0)
    ...     log.write_columns("ATT", {"TimeUS": t_us, "DesRoll": ..., ...})
    """

    def __init__(self, path: str | os.PathLike, layouts: Mapping[str, Layout] = LAYOUTS, *,
                 static_ids: bool = True, buffer_bytes: int = 1 << 20):
        self.path = os.fspath(path)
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
        self._codecs: dict[str, _Codec] = {}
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
        self._file = os.fdopen(fd, "wb", buffering=self.buffer_bytes)
        self._state = "open"
        try:
            self._write_preamble(int(time_us))
        except BaseException:
            self.abort()
            raise
        return self

    def close(self) -> None:
        """Flush pending buffers, make the data durable and move the log to ``path``."""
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
            os.replace(self.temp_path, self.path)
            self.temp_path = None
        except BaseException:
            self.abort()
            raise
        self._state = "closed"

    def abort(self) -> None:
        """Drop everything written: close and delete the temporary file; ``path`` is left untouched."""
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

    def _codec(self, name: str) -> _Codec:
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
        codec = self._codecs[name] = _Codec(lay, type_id)
        return codec

    def _free_id(self) -> int:
        taken = self._used_ids | {FMT_ID} | {LAYOUTS[m].type_id for m in _META_NAMES}
        # First avoid ids that a static type of this table may still claim, then take anything free.
        for avoid in (self._reserved_static, set()):
            for i in range(254, -1, -1):
                if i not in taken and i not in avoid:
                    return i
        raise ValueError("no free message id left: a DataFlash log holds at most 256 message types")

    def _fmt_bytes(self, codec: _Codec, time_us: int) -> bytes:
        lay = codec.layout
        fmt = _pack_record(self._codec("FMT"), (codec.type_id, lay.length, lay.name, lay.format, lay.columns_text))
        if codec.name == "FMT":
            return fmt
        return fmt + self._fmtu_bytes(codec, time_us)

    def _fmtu_bytes(self, codec: _Codec, time_us: int) -> bytes:
        lay = codec.layout
        # pymavlink 2.4.50's record-by-record reader (DFReader_binary._parse_next, used by mavlogdump) takes the
        # first FMTU field for FmtType, as in the layout before TimeUS was added. A stamp of 0..255 that happens
        # to be a defined id then makes it crash, so FMTU stamps are kept at 256 us or later. Real logs never
        # come near: logging starts long after boot.
        return _pack_record(self._codec("FMTU"), (max(int(time_us), _MIN_FMTU_TIME_US), codec.type_id, lay.units,
                                                  lay.mults))

    def _write_preamble(self, time_us: int) -> None:
        fmt, fmtu, unit, mult = (self._codec(n) for n in _META_NAMES)
        pack = _pack_record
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

    def _announce(self, codec: _Codec, time_us: int) -> None:
        if codec.name not in self._announced:
            self._emit(self._fmt_bytes(codec, time_us), 2)
            self._announced.add(codec.name)

    def _emit(self, data, n_records: int) -> None:
        if self._state != "open":
            raise ValueError(f"{self.path}: the writer is not open ({self._state})")
        self._file.write(data)
        self.records_written += n_records
        self.bytes_written += len(data) if isinstance(data, (bytes, bytearray)) else data.nbytes

    def _user_codec(self, name: str) -> _Codec:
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
        data = _pack_record(codec, values)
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
        mat = _encode_columns(codec, columns)
        if mat.shape[0] == 0:
            return
        if name not in self._announced:
            self._announce(codec, int(_times(codec, mat[:1])[0]) if codec.timed else 0)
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
            parts.append((codec, _encode_columns(codec, columns)))
        self._write_merged(parts)

    def _write_merged(self, parts: list[tuple[_Codec, np.ndarray]]) -> None:
        """Write encoded blocks (codec, (n, length) uint8) as one stream ordered by TimeUS (stable)."""
        parts = [(c, m) for c, m in parts if m.shape[0]]
        if not parts:
            return
        # Blocks of the same type (e.g. one per BAT instance) share one matrix; the sort still runs over the blocks
        # in the order given, so ties keep block order.
        groups: dict[str, int] = {}
        gmats: list[list[np.ndarray]] = []
        gcodecs: list[_Codec] = []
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
        times = np.concatenate([_times(c, m) for c, m in parts])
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
        cuts: dict[int, list[_Codec]] = {}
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
        data = _pack_record(codec, (time_us, text), truncate_text=True)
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
        self._blocks: list[tuple[_Codec, np.ndarray]] = []
        self._rows: dict[str, list[bytes]] = {}
        self._n = 0

    def __len__(self) -> int:
        """Number of records waiting."""
        return self._n

    def add(self, name: str, *values) -> None:
        """Queue one record (values as for :meth:`DataFlashWriter.write`)."""
        codec = self._timed_codec(name)
        self._rows.setdefault(name, []).append(_pack_record(codec, values))
        self._n += 1

    def add_columns(self, name: str, columns: Mapping[str, object]) -> None:
        """Queue many records of one type (columns as for :meth:`DataFlashWriter.write_columns`)."""
        codec = self._timed_codec(name)
        self._gather_rows()
        mat = _encode_columns(codec, columns)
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
                early = _times(codec, mat) < np.uint64(max(int(until_us), 0))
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

    def _timed_codec(self, name: str) -> _Codec:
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
