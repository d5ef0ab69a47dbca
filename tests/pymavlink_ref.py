"""pymavlink as the reference reader of DataFlash logs, for the tests of our reader and our writer."""

from __future__ import annotations

import os


def pymavlink_records(path, fast_index: bool = True):
    """Every message pymavlink yields when iterating the whole log, as (name, to_dict()).

    ``fast_index`` picks pymavlink's indexer (its Cython one, the default, or its Python one)."""
    from pymavlink import DFReader

    old = os.environ.get("PYMAVLINK_FAST_INDEX")
    os.environ["PYMAVLINK_FAST_INDEX"] = "1" if fast_index else "0"
    try:
        r = DFReader.DFReader_binary(str(path), zero_time_base=True)
    finally:
        if old is None:
            os.environ.pop("PYMAVLINK_FAST_INDEX")
        else:
            os.environ["PYMAVLINK_FAST_INDEX"] = old
    out = []
    while True:
        m = r.recv_msg()
        if m is None:
            break
        out.append((m.get_type(), m.to_dict()))
    return out
