"""Run every benchmark in bench/ in turn (``make bench``). Each prints its own ratio against its anchor.

``--write-docs`` also writes what each printed into its block of docs/benchmarks.md
(``<!-- generated: bench.NAME ... -->``), with the date and the machine's CPU count; ``--only`` picks some::

    python -m bench.run_all --write-docs --only bench_sitl,bench_tlog
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import importlib
import io
import os
import pathlib
import re
import sys

BENCHES = ["bench.bench_ingest", "bench.bench_startup", "bench.bench_tlog", "bench.bench_memory", "bench.bench_dataflash_writer",
           "bench.bench_sitl", "bench.bench_identify", "bench.bench_dispatch",
           "bench.bench_companion_loop", "bench.bench_fleet", "bench.bench_json_physics", "bench.bench_plan"]
DOC = pathlib.Path(__file__).resolve().parent.parent / "docs" / "benchmarks.md"


class _Tee(io.TextIOBase):
    """Prints as usual and keeps a copy."""

    def __init__(self, out):
        self.out, self.kept = out, io.StringIO()

    def write(self, s):
        self.kept.write(s)
        return self.out.write(s)

    def flush(self):
        self.out.flush()


def write_doc(name: str, printed: str, doc: pathlib.Path = DOC) -> bool:
    """Replace the body of block ``name`` in ``doc`` with ``printed``; False if the doc has no such block."""
    text = doc.read_text(encoding="utf-8")
    block = re.compile(rf"(<!-- generated: {re.escape(name)}(?:;[^>]*)? -->)(.*?)(<!-- /generated: {re.escape(name)} -->)",
                       re.S)
    when = datetime.date.today().isoformat()
    body = (f"*Measured by `python -m {name}` on {when} ({os.cpu_count()} CPUs); refreshed by "
            f"`python -m bench.run_all --write-docs`.*\n\n```\n{printed.rstrip()}\n```")
    new, n = block.subn(lambda m: f"{m.group(1)}\n{body}\n{m.group(3)}", text)
    if n:
        doc.write_text(new, encoding="utf-8")
    return bool(n)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--write-docs", action="store_true", help="write each benchmark's output into docs/benchmarks.md")
    ap.add_argument("--only", default="", help="comma-separated benchmark names (bench_sitl or bench.bench_sitl)")
    args = ap.parse_args(argv)
    names = BENCHES
    if args.only:
        wanted = {n if n.startswith("bench.") else f"bench.{n}" for n in args.only.split(",") if n.strip()}
        unknown = wanted - set(BENCHES)
        if unknown:
            ap.error(f"unknown benchmark(s): {', '.join(sorted(unknown))}")
        names = [n for n in BENCHES if n in wanted]
    code = 0
    for name in names:
        print(f"== {name}", flush=True)
        mod = importlib.import_module(name)
        tee = _Tee(sys.stdout)
        with contextlib.redirect_stdout(tee):
            rc = int(mod.main([]) or 0)
        code |= rc
        if args.write_docs:
            if rc:
                print(f"{name} failed (exit {rc}): docs/benchmarks.md left as it was", file=sys.stderr)
            elif not write_doc(name, tee.kept.getvalue()):
                print(f"docs/benchmarks.md has no block for {name}", file=sys.stderr)
    return code


if __name__ == "__main__":
    sys.exit(main())
