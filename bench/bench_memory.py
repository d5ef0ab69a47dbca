"""Peak memory of ``logtools ingest`` on a 1 GB DataFlash log (goal: well under 3x the file size).

Writes a ~1 GB synthetic hybrid log (bench.longlog, about 50 h of flight) in a temporary folder, runs the real
command in a child process and reads the child's peak resident set size from the kernel (getrusage). The file is
memory-mapped, so the pages of it that are read count in that figure too.

Run: ``.venv/bin/python -m bench.bench_memory [--gb 1.0]``.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gb", type=float, default=1.0)
    args = ap.parse_args(argv)
    from bench.longlog import write_long_log

    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "big.bin")
        hours = args.gb * 1e9 / 20.2e6  # the long log runs at about 20.2 MB per hour of flight
        t = time.perf_counter()
        write_long_log(path, hours)
        size = os.path.getsize(path)
        print(f"wrote {size / 1e9:.2f} GB ({hours:.0f} h of flight) in {time.perf_counter() - t:.1f} s")
        out = os.path.join(d, "big.parquet")
        t = time.perf_counter()
        res = subprocess.run([sys.executable, "-m", "logtools.cli", "ingest", path, "-o", out, "-q"],
                             capture_output=True, text=True)
        wall = time.perf_counter() - t
        if res.returncode != 0:
            print(res.stderr)
            return 1
        peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024  # kB on Linux
        print(f"logtools ingest: {wall:.1f} s ({size / 1e6 / wall:.0f} MB/s), peak RSS {peak / 1e9:.2f} GB "
              f"= {peak / size:.2f} x the file size (goal < 3x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
