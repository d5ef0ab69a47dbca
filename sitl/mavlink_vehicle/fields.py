"""Scalar fields as MAVLink carries them: integers clipped to their wire range, NUL-terminated text."""

from __future__ import annotations

import math


def wire_int(x: float, lo: int, hi: int) -> int:
    """``x`` rounded to an integer wire field of range ``lo..hi``, clipped; NaN becomes ``lo`` (never raises)."""
    if not math.isfinite(x):
        return lo if math.isnan(x) else (hi if x > 0 else lo)
    return int(min(max(round(x), lo), hi))


def text_field(b) -> str:
    """A char[] field (bytes or str) as the text before its first NUL."""
    if isinstance(b, bytes):
        b = b.decode("ascii", "replace")
    return str(b).split("\x00", 1)[0]


def int32(x: float) -> int:
    """``x`` as an int32 field (clipped)."""
    return wire_int(x, -2**31, 2**31 - 1)


def lat_e7(lat_deg: float) -> int:
    """A latitude as the wire's degrees × 1e7 (clipped to ±90°)."""
    return wire_int(lat_deg * 1e7, -900000000, 900000000)


def lon_e7(lon_deg: float) -> int:
    """A longitude as the wire's degrees × 1e7 (clipped to ±180°)."""
    return wire_int(lon_deg * 1e7, -1800000000, 1800000000)
