"""The DataFlash (``.bin``) format's byte-level facts, one table for the reader (``logtools.readers.dataflash``) and
the writer (``sitl.flightlog.codec`` and ``sitl.flightlog.writer``).

Record framing: ``A3 95 <type id>`` then the packed little-endian payload; the payload's length is known only from
the FMT record of that id. FMT describes itself as id 128, 89 bytes, format ``BBnNZ`` (LOGS.md §B.5).

Format characters (:data:`FORMAT_CHARS`): each is stored as a fixed-size little-endian field; ``c C e E`` store
``round(value * 100)`` and ``L`` stores ``round(degrees * 1e7)``, which the reader divides back out (as pymavlink does).

The ``M`` rule. ArduPilot writes ``M`` (the flight mode) as ``uint8_t``; pymavlink's DFReader decodes it as a
*signed* byte. The two agree for 0..127 and differ above. Our reader follows pymavlink (``read_dtype`` int8), so its
values equal pymavlink's on every log; our writer stores uint8 as ArduPilot does but accepts only 0..127, so a log we
write reads back the same under either convention. ArduCopter's mode numbers are all below 128.
"""

from __future__ import annotations

from dataclasses import dataclass

HEAD1, HEAD2 = 0xA3, 0x95
HEADER_LEN = 3            # HEAD1 HEAD2 <type id>
FMT_ID = 128
FMT_LEN = 89
FMT_FORMAT = "BBnNZ"
FMT_COLUMNS = ("Type", "Length", "Name", "Format", "Columns")


@dataclass(frozen=True)
class FormatChar:
    """How one format character is stored.

    kind : "int", "float", "str" or "array" (int16[32]).
    dtype : numpy dtype of the stored field (as ArduPilot writes it).
    read_dtype : numpy dtype the reader decodes it with (differs from ``dtype`` only for ``M``, see the module).
    code : ``struct`` code of the stored field.
    type_name : C type, for messages.
    scale : stored integer = round(value * scale); the reader divides by it.
    lo, hi : the integer range the writer accepts (before scaling back), ints only.
    """

    kind: str
    dtype: object
    read_dtype: object
    code: str
    type_name: str
    size: int
    scale: float = 1.0
    lo: int = 0
    hi: int = 0


def _int(dtype: str, code: str, bits: int, signed: bool, scale: float = 1.0, *, read_dtype=None,
         hi: int | None = None) -> FormatChar:
    lo, top = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if signed else (0, (1 << bits) - 1)
    return FormatChar("int", dtype, read_dtype or dtype, code, f"{'' if signed else 'u'}int{bits}", bits // 8,
                      scale, lo, top if hi is None else hi)


def _other(kind: str, dtype, code: str, type_name: str, size: int, **kw) -> FormatChar:
    return FormatChar(kind, dtype, dtype, code, type_name, size, **kw)


FORMAT_CHARS: dict[str, FormatChar] = {
    "b": _int("i1", "b", 8, True), "B": _int("u1", "B", 8, False),
    "M": _int("u1", "B", 8, False, read_dtype="i1", hi=127),   # the M rule (module docstring)
    "h": _int("<i2", "h", 16, True), "H": _int("<u2", "H", 16, False),
    "i": _int("<i4", "i", 32, True), "I": _int("<u4", "I", 32, False),
    "q": _int("<i8", "q", 64, True), "Q": _int("<u8", "Q", 64, False),
    "c": _int("<i2", "h", 16, True, 100.0), "C": _int("<u2", "H", 16, False, 100.0),
    "e": _int("<i4", "i", 32, True, 100.0), "E": _int("<u4", "I", 32, False, 100.0),
    "L": _int("<i4", "i", 32, True, 1.0e7),
    "f": _other("float", "<f4", "f", "float32", 4), "d": _other("float", "<f8", "d", "float64", 8),
    "g": _other("float", "<f2", "e", "float16", 2),   # half float, newer firmware only
    "n": _other("str", "S4", "4s", "char[4]", 4), "N": _other("str", "S16", "16s", "char[16]", 16),
    "Z": _other("str", "S64", "64s", "char[64]", 64),
    "a": FormatChar("array", ("<i2", (32,)), ("<i2", (32,)), "32h", "int16[32]", 64, 1.0, -(1 << 15), (1 << 15) - 1),
}
FORMAT_SIZES: dict[str, int] = {c: s.size for c, s in FORMAT_CHARS.items()}
STRING_FORMATS = frozenset(c for c, s in FORMAT_CHARS.items() if s.kind == "str")

# Unit id -> label, in the order and spelling ArduCopter 4.6.2's UNIT records give (read from the 4.6.2 log
# tests/data/logs/amc_backend_log_80k.bin).
UNITS: dict[str, str] = {
    "-": "", "?": "UNKNOWN", "A": "A", "a": "Ah", "d": "deg", "b": "B", "B": "B/s", "k": "deg/s",
    "D": "deglatitude", "e": "deg/s/s", "E": "rad/s", "G": "Gauss", "h": "degheading", "i": "A.s", "J": "W.s",
    "l": "l", "L": "rad/s/s", "m": "m", "n": "m/s", "o": "m/s/s", "O": "degC", "%": "%", "S": "satellites",
    "s": "s", "q": "rpm", "r": "rad", "U": "deglongitude", "u": "ppm", "v": "V", "P": "Pa", "w": "Ohm",
    "W": "Watt", "X": "W.h", "y": "l/s", "Y": "us", "z": "Hz", "#": "instance",
}

# Multiplier id -> factor, in the 4.6.2 log's MULT order. The log stores each as a double converted from a 32-bit
# float (0.1 appears as 0.10000000149011612); the nominal decimal value is kept here and the writer reproduces the
# float32 rounding when it writes MULT records. '-' (0) means "no multiplier".
MULTS: dict[str, float] = {
    "-": 0.0, "?": 1.0, "2": 1e2, "1": 1e1, "0": 1.0, "A": 1e-1, "B": 1e-2, "C": 1e-3, "D": 1e-4, "E": 1e-5,
    "F": 1e-6, "G": 1e-7, "I": 1e-9, "!": 3.6, "/": 3600.0,
}
