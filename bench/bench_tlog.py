"""How fast the vectorised tlog reader gets the messages a hybrid analysis needs, against pymavlink.

Workload: from one ``.tlog``, every LOCAL_POSITION_NED, ATTITUDE, SYS_STATUS, BATTERY_STATUS, GENERATOR_STATUS and
EFI_STATUS message (types absent from the log cost their lookup only). Two ways, timed best of ``--repeat`` in the same
run, page cache warm:

* ``pymavlink``  the way a user writes it: ``mavutil.mavlink_connection(path)`` (the mmap index of the whole file),
  then ``recv_match(type=[...])`` until it returns None, with ``to_dict()`` on every message;
* ``TlogLog``    ``TlogLog(path).open()`` (walk and CRC-check every frame) and one ``read()`` per type.

Default input: the shared fixture pymavlink_swift_flight.tlog (5.9 MB) concatenated in a temporary folder
until it reaches ``--target-mb`` (30 MB), as a stand-in for a long hybrid flight. A path given on the command line is
used as it is.

Run: ``.venv/bin/python -m bench.bench_tlog [PATH]`` (or the file as a script from the repository root).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import shutil
import sys
import tempfile
import time

# pymavlink's mavutil picks its MAVLink version when first imported (GENERATOR_STATUS is MAVLink 2 only).
os.environ.setdefault("MAVLINK20", "1")

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

from logtools.readers.tlog import TlogLog  # noqa: E402

TYPES = ["LOCAL_POSITION_NED", "ATTITUDE", "SYS_STATUS", "BATTERY_STATUS", "GENERATOR_STATUS", "EFI_STATUS"]
from tests.logpaths import SHARED_FIXTURES  # noqa: E402  (the one place that says where the fixtures are)

DEFAULT_LOG = SHARED_FIXTURES / "pymavlink_swift_flight.tlog"


def with_pymavlink(path: str) -> dict[str, int]:
    """Messages per type, read the way pymavlink's documentation and examples read a log."""
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(path)
    counts = dict.fromkeys(TYPES, 0)
    try:
        while True:
            msg = conn.recv_match(type=TYPES)
            if msg is None:
                break
            msg.to_dict()
            counts[msg.get_type()] += 1
    finally:
        conn.close()
    return counts


def with_tlog(path: str) -> dict[str, int]:
    """Messages per type with the vectorised reader (every column of every type decoded)."""
    with TlogLog(path) as log:
        tables = {name: log.read(name) for name in TYPES}
    return {name: 0 if t is None else len(t) for name, t in tables.items()}


def _best(fn, path: str, repeat: int) -> tuple[float, dict[str, int]]:
    best, out = float("inf"), {}
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn(path)
        best = min(best, time.perf_counter() - t0)
    return best, out


def concatenated(src: pathlib.Path, target_mb: float, folder: str) -> str:
    """``src`` repeated end to end until the file reaches ``target_mb`` (a tlog has no header, so this is a tlog)."""
    dst = os.path.join(folder, f"{src.stem}_x.tlog")
    size = src.stat().st_size
    copies = max(1, round(target_mb * 1e6 / size))
    with open(dst, "wb") as out:
        for _ in range(copies):
            with open(src, "rb") as f:
                shutil.copyfileobj(f, out)
    return dst


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("path", nargs="?", help=f"a .tlog (default: {DEFAULT_LOG.name} concatenated to --target-mb)")
    ap.add_argument("--target-mb", type=float, default=30.0, help="size of the default concatenated input")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)

    with tempfile.TemporaryDirectory(prefix="bench-tlog-") as tmp:
        if args.path:
            path = args.path
        else:
            if not DEFAULT_LOG.exists():
                print(f"{DEFAULT_LOG} not found; give a .tlog path", file=sys.stderr)
                return 2
            path = concatenated(DEFAULT_LOG, args.target_mb, tmp)
        size = os.path.getsize(path)
        # Alternate the two so that both see the same machine load; keep each one's best.
        t_ref, t_ours = float("inf"), float("inf")
        ref = ours = {}
        for _ in range(args.repeat):
            dt, ref = _best(with_pymavlink, path, 1)
            t_ref = min(t_ref, dt)
            dt, ours = _best(with_tlog, path, 1)
            t_ours = min(t_ours, dt)

    total = sum(ours.values())
    print(f"{os.path.basename(path)}: {size / 1e6:.1f} MB, {total} messages of {len(TYPES)} types, "
          f"best of {args.repeat}")
    print(f"  pymavlink recv_match+to_dict  {t_ref * 1e3:9.1f} ms  {size / t_ref / 1e6:7.1f} MB/s")
    print(f"  TlogLog open+read            {t_ours * 1e3:9.1f} ms  {size / t_ours / 1e6:7.1f} MB/s")
    print(f"  speed ratio                  {t_ref / t_ours:9.1f} x")
    if ref != ours:
        print(f"  counts differ: pymavlink {ref}, TlogLog {ours}")
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
