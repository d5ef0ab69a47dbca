"""DataFlash record encoding: one record from Python values, or a block of records of one type from columns.

:class:`Codec` is what one message layout with one type id needs to be encoded; :func:`pack_record` packs a single
record, :func:`encode_columns` a block (a numpy structured array turned into bytes in one go, since the simulated
vehicle logs hours of 10-50 Hz data). How each format character is stored is :data:`infra.dataflash.FORMAT_CHARS`.

Value convention
----------------
The codec takes **the numbers pymavlink's reader gives back**, so writing what was read is a round trip:

* ``c C e E`` (int16/uint16/int32/uint32 "× 100"): pass the physical value; the stored integer is
  ``round(value * 100)``. E.g. XKF1.Roll is ``c``: pass 12.34 (deg), the log holds 1234.
* ``L`` (int32 latitude/longitude): pass degrees; the stored integer is ``round(value * 1e7)``.
* plain integers (``b B M h H i I q Q``, and ``a`` = int16[32]): pass integers; floats are rounded to the nearest
  integer (never truncated), NaN is refused.
* ``M`` (the flight mode): 0..127 only, so the log reads back the same whether the reader takes the byte as unsigned
  (ArduPilot) or signed (pymavlink); the M rule of :mod:`infra.dataflash`.
* ``f d g``: stored as float32 / float64 / float16. NaN and ±inf are kept (ArduPilot logs NaN for "not available").
* ``n N Z`` (char[4]/[16]/[64]): pass ``str`` (ASCII) or ``bytes``; stored NUL padded, without a terminator when
  the text fills the field.

pymavlink divides ``c C e E`` by 100 and ``L`` by 1e7 when reading, so the values read back equal the values written
up to the format's resolution (0.01 or 1e-7) and exactly when the value was already on that grid. The FMTU
multipliers are metadata only; the codec never applies them (applying both would scale twice).

Rounding is round-half-to-even both in :func:`pack_record` and in :func:`encode_columns`, so one record encoded
either way gives identical bytes.

Errors
------
The wrong number of values, a missing or unknown column, text that is not ASCII or longer than its field, NaN in an
integer field, or a value that does not fit its stored type raises :class:`ValueError` naming the message and field.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping

import numpy as np

from infra.dataflash import FORMAT_CHARS, FORMAT_SIZES, HEAD1, HEAD2, HEADER_LEN, FormatChar
from sitl.flightlog.layouts import Layout

# The byte table's numpy dtypes must have the sizes the FMT records announce.
assert all(np.dtype(s.dtype if not isinstance(s.dtype, tuple) else [("x",) + s.dtype]).itemsize == FORMAT_SIZES[c]
           for c, s in FORMAT_CHARS.items())


def _describe(spec: FormatChar, ch: str) -> str:
    """Human description of a stored integer type, for error messages."""
    if spec.scale != 1.0:
        return (f"{spec.type_name} ('{ch}' stores round(value*{spec.scale:g}), so "
                f"{spec.lo / spec.scale:.10g}..{spec.hi / spec.scale:.10g})")
    return f"{spec.type_name} ({ch!r}, {spec.lo}..{spec.hi})"


class Codec:
    """Everything needed to encode one layout with one message id."""

    def __init__(self, layout: Layout, type_id: int):
        self.layout = layout
        self.name = layout.name
        self.type_id = type_id
        self.length = layout.length
        self.specs = [FORMAT_CHARS[ch] for ch in layout.format]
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
def _scalar_int(codec: Codec, i: int, v) -> int:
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


def _scalar_text(codec: Codec, i: int, v, truncate: bool = False) -> bytes:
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


def pack_record(codec: Codec, values: tuple, truncate_text: bool = False) -> bytes:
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
def _numeric(codec: Codec, i: int, arr: np.ndarray) -> np.ndarray:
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


def _bad_value(codec: Codec, i: int, arr: np.ndarray, ok: np.ndarray, what: str) -> ValueError:
    """The error for the first element of ``arr`` where ``ok`` is False."""
    k = int(np.flatnonzero(~ok.reshape(-1))[0])
    row = ""
    if arr.ndim:
        row = f" (row {k // (arr.size // arr.shape[0]) if arr.shape[0] else k})"
    return ValueError(f"{codec.where(i)}: value {arr.reshape(-1)[k].item()!r}{row} {what}")


def _column_int(codec: Codec, i: int, arr: np.ndarray) -> np.ndarray:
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


def _column_float(codec: Codec, i: int, arr: np.ndarray) -> np.ndarray:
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


def _column_text(codec: Codec, i: int, arr: np.ndarray) -> np.ndarray:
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


def encode_columns(codec: Codec, columns: Mapping[str, object]) -> np.ndarray:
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


def record_times(codec: Codec, mat: np.ndarray) -> np.ndarray:
    """TimeUS of each encoded record (the uint64 right after the header)."""
    return np.ascontiguousarray(mat[:, HEADER_LEN:HEADER_LEN + 8]).view("<u8").reshape(-1)
