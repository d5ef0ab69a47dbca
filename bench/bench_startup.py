"""``logtools ingest`` as a whole process against a plain pymavlink script as a whole process, on small logs.

On a log of a few MB the interpreter's start and the imports cost as much as the reading, so the honest comparison
is two commands a user would type, timed from fork to exit:

* ``pymavlink``  ``python SCRIPT LOG``: ``mavutil.mavlink_connection(LOG)``, then ``recv_match(type=[...])`` over the
  message types the canonical dataset reads (:data:`bench.bench_ingest.TYPES`) with ``to_dict()`` on each;
* ``logtools``   ``logtools ingest LOG -o OUT.parquet --force -q``: read, channels, resample to 10 Hz, write Parquet.

Inputs: synthetic hybrid DataFlash logs of about 1 MB and 4 MB (:mod:`bench.longlog`), the real 1 MB
``beast_sample.bin`` of the tests, and the real 3 MB ``dronekit_log171.bin`` when the shared fixtures are there. Each pair runs ``--repeat`` times, interleaved, page cache
warm; the median is reported, and the ratio pymavlink / logtools (above 1: logtools finishes first).

Run: ``.venv/bin/python -m bench.bench_startup``.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time

os.environ.setdefault("MAVLINK20", "1")

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

from bench.bench_ingest import TYPES  # noqa: E402
from tests.logpaths import SHARED_FIXTURES  # noqa: E402

PYMAVLINK_SCRIPT = f"""
import sys
from pymavlink import mavutil
conn = mavutil.mavlink_connection(sys.argv[1])
n = 0
while True:
    msg = conn.recv_match(type={TYPES!r})
    if msg is None:
        break
    msg.to_dict()
    n += 1
print(n)
"""

#: Seconds of synthetic flight for about 1 MB and 4 MB (bench.longlog writes about 5.6 kB per second of flight).
SIZES_S = {"1 MB": 180.0, "4 MB": 720.0}
#: A real 1 MB log that ships with the tests (ArduCopter 3.6.4, no battery monitor).
SMALL_REAL = pathlib.Path(__file__).resolve().parent.parent / "tests" / "data" / "logs" / "beast_sample.bin"


def _logtools_command() -> list[str]:
    script = pathlib.Path(sys.executable).with_name("logtools")
    if script.exists():
        return [str(script)]
    return [sys.executable, "-c", "import sys; from logtools.cli import main; sys.exit(main())"]


def _wall(cmd: list[str]) -> float:
    t = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                   env={**os.environ, "MAVLINK20": "1"})
    return time.perf_counter() - t


def compare(log: str, out_dir: str, repeat: int) -> tuple[float, float]:
    """Median wall seconds of (pymavlink script, logtools ingest) on ``log``."""
    script = os.path.join(out_dir, "read_with_pymavlink.py")
    with open(script, "w", encoding="utf-8") as f:
        f.write(PYMAVLINK_SCRIPT)
    ref_cmd = [sys.executable, script, log]
    ours_cmd = _logtools_command() + ["ingest", log, "-o", os.path.join(out_dir, "out.parquet"), "--force", "-q"]
    _wall(ref_cmd), _wall(ours_cmd)  # warm the page cache and the bytecode caches
    ref, ours = [], []
    for _ in range(repeat):
        ref.append(_wall(ref_cmd))
        ours.append(_wall(ours_cmd))
    return statistics.median(ref), statistics.median(ours)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7)
    args = ap.parse_args(argv)
    from bench.longlog import write_long_log

    with tempfile.TemporaryDirectory() as d:
        logs = []
        for label, seconds in SIZES_S.items():
            path = os.path.join(d, f"synthetic_{label.replace(' ', '')}.bin")
            write_long_log(path, seconds / 3600.0)
            logs.append((f"synthetic hybrid ({label})", path))
        logs.append(("beast_sample.bin (real, ArduCopter 3.6.4)", str(SMALL_REAL)))
        real = SHARED_FIXTURES / "dronekit_log171.bin"
        if real.exists():
            logs.append(("dronekit_log171.bin (real, ArduCopter 3.3)", str(real)))
        print(f"whole processes, median of {args.repeat}, page cache warm")
        print(f"{'log':<44} {'MB':>5} {'pymavlink s':>12} {'logtools s':>11} {'ratio':>6}")
        for label, path in logs:
            ref, ours = compare(path, d, args.repeat)
            print(f"{label:<44} {os.path.getsize(path) / 1e6:>5.1f} {ref:>12.3f} {ours:>11.3f} {ref / ours:>6.2f}")
        print("ratio = pymavlink script / logtools ingest (above 1: logtools ingest finishes first, "
              "and it also resamples and writes Parquet)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
