"""How fast the DataFlash writer turns simulator output into a log (records per second).

Workload: one hour of ATT, POS, XKF1, CTUN, BAT x3 (instances 0-2), GEN and EFI, each at 10 Hz
(9 streams x 36 000 = 324 000 records, ~15 MB). Three ways of writing it are timed, best of ``--repeat``:

* ``columns``      one write_columns() call per stream (no interleaving: the fastest the encoder goes);
* ``interleaved``  one write_records_interleaved() call for the whole hour, merged by TimeUS;
* ``buffer-5s``    the vehicle pattern: a RecordBuffer fed 5 s blocks of every stream, flushed every 5 s;
* ``write``        single-record write() calls on 1/20 of the workload, for scale.

Run: ``.venv/bin/python -m bench.bench_dataflash_writer`` (or the file as a script from the repository root).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import tempfile
import time

import numpy as np

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

from sitl.flightlog.layouts import LAYOUTS  # noqa: E402
from sitl.flightlog.writer import DataFlashWriter  # noqa: E402

RATE_HZ = 10
STREAMS = [("ATT", {}), ("POS", {}), ("XKF1", {"C": 0}), ("CTUN", {}), ("BAT", {"Inst": 0}), ("BAT", {"Inst": 1}),
           ("BAT", {"Inst": 2}), ("GEN", {"mode": 1}), ("EFI", {"IDX": 0})]


def make_streams(seconds: float, rng: np.random.Generator) -> list[tuple[str, dict[str, np.ndarray]]]:
    """Plausible columns for every stream: floats random, integers small, positions near a home point."""
    n = int(seconds * RATE_HZ)
    t = np.arange(n, dtype=np.uint64) * np.uint64(1_000_000 // RATE_HZ) + np.uint64(5_000_000)
    out = []
    for k, (name, fixed) in enumerate(STREAMS):
        lay = LAYOUTS[name]
        cols: dict[str, np.ndarray] = {"TimeUS": t + np.uint64(k * 1000)}
        for ch, col in zip(lay.format[1:], lay.columns[1:]):
            if col in fixed:
                cols[col] = np.full(n, fixed[col])
            elif ch == "L":
                cols[col] = 52.0 + rng.uniform(-0.01, 0.01, n)
            elif ch in "cC":
                cols[col] = rng.uniform(0, 300, n)
            elif ch in "eE":
                cols[col] = rng.uniform(0, 1e4, n)
            elif ch in "fd":
                cols[col] = rng.normal(0, 10, n)
            else:
                cols[col] = rng.integers(0, 100, n)
        out.append((name, cols))
    return out


def _best(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3600.0, help="simulated flight time (default 1 h)")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    streams = make_streams(args.seconds, np.random.default_rng(1))
    n_records = sum(len(c["TimeUS"]) for _, c in streams)

    with tempfile.TemporaryDirectory(prefix="bench-dfw-") as tmp:
        path = os.path.join(tmp, "hour.bin")

        def by_columns():
            with DataFlashWriter(path) as w:
                for name, cols in streams:
                    w.write_columns(name, cols)

        def interleaved():
            with DataFlashWriter(path) as w:
                w.write_records_interleaved(streams)

        block_s = 5.0
        n_block = int(block_s * RATE_HZ)
        blocks = []  # pre-sliced so the timing is the writer's, not the slicing's
        for a in range(0, len(streams[0][1]["TimeUS"]), n_block):
            blocks.append([(name, {c: v[a:a + n_block] for c, v in cols.items()}) for name, cols in streams])

        def buffered():
            with DataFlashWriter(path) as w:
                buf = w.buffer()
                for blk in blocks:
                    for name, cols in blk:
                        buf.add_columns(name, cols)
                    buf.flush()

        rows = []
        for name, cols in streams:
            m = len(cols["TimeUS"]) // 20
            names = list(cols)
            rows.extend((name, tuple(cols[c][k].item() for c in names)) for k in range(m))

        def single():
            with DataFlashWriter(path) as w:
                for name, values in rows:
                    w.write(name, *values)

        results = []
        for label, fn, count in [("columns", by_columns, n_records), ("interleaved", interleaved, n_records),
                                 ("buffer-5s", buffered, n_records), ("write", single, len(rows))]:
            dt = _best(fn, args.repeat)
            size = os.path.getsize(path)
            results.append((label, count, dt, size))

    print(f"DataFlash writer, {args.seconds:g} s of {len(streams)} streams at {RATE_HZ} Hz "
          f"({n_records} records), best of {args.repeat}")
    for label, count, dt, size in results:
        print(f"  {label:12s} {count:8d} records  {dt * 1e3:9.1f} ms  {count / dt / 1e6:7.2f} M records/s  "
              f"{size / dt / 1e6:8.1f} MB/s (file {size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
