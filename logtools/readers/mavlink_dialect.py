"""MAVLink message layouts from pymavlink's generated dialect modules: each message's id, ``crc_extra`` and
payload as a packed numpy structured dtype (``unpacker`` format, ``ordered_fieldnames``, ``fieldtypes``), so nothing
in the tlog reader states the layout of any message by hand.
"""

from __future__ import annotations

import functools
import importlib
import re
from dataclasses import dataclass

import numpy as np

from infra.errors import LogError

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
