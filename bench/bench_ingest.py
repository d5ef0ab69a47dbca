"""``logtools ingest`` of a long hybrid DataFlash log against the way a user reads it with pymavlink.

Anchor (measured in the same run, on the same file, page cache warm): ``mavutil.mavlink_connection(path)``, then a
``recv_match(type=[...])`` loop over the message types the canonical dataset needs, with ``to_dict()`` on each.
Ours: the full ``logtools.ingest`` (walk, decode, channels, resample to 10 Hz), and the reader alone on the same
types. Prints times, MB/s and the ratio to the anchor.

Run: ``.venv/bin/python -m bench.bench_ingest [--hours H]`` (default 3 h of flight, about 100 MB).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

os.environ.setdefault("MAVLINK20", "1")

#: What the canonical dataset reads (logtools.channels): EKF, attitude, the position fallbacks, power, generators.
TYPES = ["XKF1", "NKF1", "EKF1", "ATT", "POS", "GPS", "ORGN", "BAT", "CURR", "GEN", "RICH", "LOEG", "EFI", "IEFC",
         "IE24", "PARM", "MSG"]


def anchor_pymavlink(path: str) -> int:
    from pymavlink import mavutil

    m = mavutil.mavlink_connection(path)
    n = 0
    while True:
        msg = m.recv_match(type=TYPES)
        if msg is None:
            break
        msg.to_dict()
        n += 1
    return n


def ours_reader(path: str) -> int:
    from logtools.readers.dataflash import DataFlashLog

    n = 0
    with DataFlashLog(path) as log:
        for t in TYPES:
            tab = log.read(t)
            if tab is not None:
                for col in tab.columns:  # every field decoded, as to_dict() does
                    tab.columns[col]
                n += len(tab)
    return n


def ours_ingest(path: str) -> int:
    import logtools

    return len(logtools.ingest(path))


def best(fn, path, repeat):
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn(path)
        times.append(time.perf_counter() - t)
    return min(times), out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=3.0)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    from bench.longlog import write_long_log

    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "long.bin")
        write_long_log(path, args.hours)
        mb = os.path.getsize(path) / 1e6
        t_ref, n_ref = best(anchor_pymavlink, path, max(1, args.repeat - 1))
        t_read, n_read = best(ours_reader, path, args.repeat)
        t_ing, rows = best(ours_ingest, path, args.repeat)
        print(f"log: {args.hours:g} h of flight, {mb:.1f} MB")
        print(f"pymavlink recv_match loop ({n_ref} msgs): {t_ref:8.3f} s  {mb / t_ref:7.1f} MB/s   (anchor)")
        print(f"logtools reader, same types ({n_read} msgs):  {t_read:8.3f} s  {mb / t_read:7.1f} MB/s   "
              f"{t_ref / t_read:5.1f}x")
        print(f"logtools.ingest ({rows} rows at 10 Hz):      {t_ing:8.3f} s  {mb / t_ing:7.1f} MB/s   "
              f"{t_ref / t_ing:5.1f}x")
        if n_read != n_ref:
            print(f"note: message counts differ ({n_read} vs {n_ref}): pymavlink adds MODE/STAT/ORGN/VER to a type filter")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
