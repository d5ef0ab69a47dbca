"""Run every benchmark in bench/ in turn (``make bench``). Each prints its own ratio against its anchor."""

from __future__ import annotations

import importlib
import sys

BENCHES = ["bench.bench_ingest", "bench.bench_tlog", "bench.bench_memory", "bench.bench_dataflash_writer",
           "bench.bench_sitl", "bench.bench_identify", "bench.bench_dispatch",
           "bench.bench_companion_loop", "bench.bench_fleet"]


def main() -> int:
    code = 0
    for name in BENCHES:
        print(f"== {name}", flush=True)
        mod = importlib.import_module(name)
        code |= int(mod.main([]) or 0)
    return code


if __name__ == "__main__":
    sys.exit(main())
