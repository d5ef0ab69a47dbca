"""pymavlink as the reference for the tlog reader's tests (test_tlog.py, test_tlog_damaged.py): one full pass of
pymavlink over a log (cached) or every message it decodes from a small one, and a tlog writer on pymavlink's own
encoder (``_TlogWriter``, ``_mav``) for the synthetic logs.
"""

from __future__ import annotations

import collections
import functools
import struct

#: the message types whose every field, header id and timestamp is compared with pymavlink's
COMPARED = ["LOCAL_POSITION_NED", "ATTITUDE", "SYS_STATUS", "BATTERY_STATUS", "GLOBAL_POSITION_INT", "HEARTBEAT",
            "GPS_RAW_INT"]


# -- pymavlink as the reference ----------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=None)
def pymavlink_reference(path: str):
    """One full pass of pymavlink over the log, the way a user iterates it (``recv_msg`` until None).

    Returns (counts without BAD_DATA, {type: [(timestamp s, sysid, compid, {field: value})]} for COMPARED types,
    [(type, file offset just after the message)] for every message).
    """
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(path)
    counts: collections.Counter = collections.Counter()
    msgs: dict[str, list] = collections.defaultdict(list)
    ends = []
    try:
        while True:
            m = conn.recv_msg()
            if m is None:
                break
            t = m.get_type()
            counts[t] += 1
            ends.append((t, conn.f.tell()))
            if t in COMPARED:
                msgs[t].append((m._timestamp, m.get_srcSystem(), m.get_srcComponent(),
                                {f: getattr(m, f) for f in m.get_fieldnames()}))
    finally:
        conn.close()
    counts.pop("BAD_DATA", None)
    return dict(sorted(counts.items())), dict(msgs), ends


def pymavlink_messages(path: str):
    """Every message pymavlink decodes from a (small, synthetic) log, in file order."""
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(path))
    out = []
    try:
        while True:
            m = conn.recv_msg()
            if m is None:
                break
            out.append(m)
    finally:
        conn.close()
    return out


# -- synthetic MAVLink 2 logs ------------------------------------------------------------------------------------------
class _TlogWriter:
    """A file-like sink for pymavlink's encoder that writes each frame as a tlog record (BE µs time first)."""

    def __init__(self, path, t0_us: int = 1_700_000_000_000_000):
        self.f = open(path, "wb")
        self.t_us = t0_us

    def write(self, frame: bytes) -> None:
        self.f.write(struct.pack(">Q", self.t_us) + bytes(frame))
        self.t_us += 20_000

    def raw(self, data: bytes) -> None:
        self.f.write(data)

    def close(self) -> None:
        self.f.close()


def _mavlink():
    """pymavlink's generated module as mavutil uses it (ardupilotmega, MAVLink 2: conftest sets MAVLINK20)."""
    from pymavlink import mavutil

    mav = mavutil.mavlink
    assert mav.WIRE_PROTOCOL_VERSION == "2.0" and hasattr(mav, "MAVLink_generator_status_message")
    return mav


def _mav(writer, sysid: int = 1, compid: int = 1):
    mav2 = _mavlink()
    return mav2, mav2.MAVLink(writer, srcSystem=sysid, srcComponent=compid)
